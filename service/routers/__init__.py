"""The /v1 routers (scenes, renders) and the unauthenticated health checks."""
