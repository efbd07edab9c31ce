"""Queue workers: Redis records, artifact storage, and the RQ jobs that run prepare, train and render.

Nothing here imports torch at module level: the service imports `records`, `storage` and `queue`, and the
worker parent process must never initialise CUDA; `jobs` imports nsff_core inside each job.
"""
