"""The job server's routers, one per resource."""
