"""pipebed job service: a FastAPI app over a SQLite job queue and worker processes."""
