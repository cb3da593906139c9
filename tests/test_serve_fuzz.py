"""Fuzz the OpenAPI schema with schemathesis on loopback: no generated request gives a 5xx.

Bounded: ``ROADPRED_FUZZ_EXAMPLES`` examples per operation (default 40 here; the benchmark
notes give the figure of a longer run), and the server keeps its size limits.
"""

# ruff: noqa: F811  (the fixtures imported from _serving)

from __future__ import annotations

import os

import pytest

from _serving import predictor, running, sample  # noqa: F401
from roadpred.serve.app import ServeConfig, create_app
from roadpred.serve.predictor import Predictor

EXAMPLES = int(os.environ.get("ROADPRED_FUZZ_EXAMPLES", "40"))


def test_fuzzed_requests_never_get_a_5xx(predictor: Predictor) -> None:
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, given, settings

    cfg = ServeConfig(max_points=200, max_windows=200, max_vehicles=50)
    failures: list[str] = []
    n = 0
    with running(create_app(predictor, cfg)) as url:
        schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
        for op in schema.get_all_operations():
            operation = op.ok()
            if operation.path == "/v1/sample-trip":
                continue  # simulates a fleet per seed: slow, not an input-parsing risk

            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                derandomize=True,
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            @given(case=operation.as_strategy())
            def check(case) -> None:  # type: ignore[no-untyped-def]
                nonlocal n
                r = case.call(base_url=url, timeout=30)
                n += 1
                if r.status_code >= 500:
                    failures.append(f"{case.method} {case.formatted_path} -> {r.status_code}")

            check()
    print(f"schemathesis: {n} requests, {len(failures)} with a 5xx")
    assert n >= 5 * EXAMPLES // 2
    assert not failures, failures[:10]
