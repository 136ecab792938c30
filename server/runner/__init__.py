"""Where jobs run: executors, the scheduler thread, the worker and the attempt protocol."""
