"""Next-segment prediction models: STATVTPred and the paper's baselines."""
