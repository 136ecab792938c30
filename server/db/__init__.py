"""The job database: job records and states (``records``), the SQLite store (``jobstore``)."""
