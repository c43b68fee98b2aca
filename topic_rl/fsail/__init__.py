"""The FSAIL protocol: session stream, evaluator, metrics, reports, runner."""
