"""``python -m roadpred`` and the ``roadpred`` script run the CLI."""

import sys


def run() -> None:
    """Load the CLI and run it; Ctrl-C while its libraries load (about two seconds) is exit
    status 130, as later, not a traceback through the imports."""
    try:
        from roadpred.cli import main
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    main()


if __name__ == "__main__":
    run()
