"""One router per module: strategy (``/v1``), health (``/healthz``, ``/readyz``), metrics."""
