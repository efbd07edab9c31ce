"""The HTTP front end (FastAPI): routers, schemas, auth and limits. It never imports torch: work goes to the
workers through the queue (worker.queue), state is read from the records (worker.records)."""
