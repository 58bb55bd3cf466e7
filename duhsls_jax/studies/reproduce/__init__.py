"""`duhsls reproduce`: every scenario of the paper (`run`) and the report beside its numbers (`report`)."""

from .report import report_markdown as report_markdown
from .run import QUICK as QUICK
from .run import ReproduceConfig as ReproduceConfig
from .run import montecarlo_results as montecarlo_results
from .run import run_reproduce as run_reproduce

__all__ = ["QUICK", "ReproduceConfig", "montecarlo_results", "report_markdown", "run_reproduce"]
