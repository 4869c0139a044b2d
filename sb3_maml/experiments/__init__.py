"""
Study machinery: run specs and their cache, the job graph (train θ, then every run that starts from
it), the backends that execute it, the jobs themselves (lone or batched SB3 learners) and markdown
summaries. Env-agnostic: a study names its envs through a ``Study`` subclass.
"""

from sb3_maml.experiments.backends import (
    Backend,
    ProcessBackend,
    RayBackend,
    SerialBackend,
    StageFailed,
    add_backend_arguments,
    backend_from_arguments,
    make_backend,
)
from sb3_maml.experiments.cache import CacheWarning, RunCache, read_csv, run_key, write_csv_atomic
from sb3_maml.experiments.graph import Job, JobGraph, Stage, with_warm_start
from sb3_maml.experiments.jobs import Study, run_job
from sb3_maml.experiments.runner import run_study
from sb3_maml.experiments.tables import MarkdownTables

__all__ = [
    "Backend",
    "CacheWarning",
    "Job",
    "JobGraph",
    "MarkdownTables",
    "ProcessBackend",
    "RayBackend",
    "RunCache",
    "SerialBackend",
    "Stage",
    "StageFailed",
    "Study",
    "add_backend_arguments",
    "backend_from_arguments",
    "make_backend",
    "read_csv",
    "run_job",
    "run_key",
    "run_study",
    "with_warm_start",
    "write_csv_atomic",
]
