"""The `duhsls` command line (`main`); one module per subcommand."""

from .main import build_parser as build_parser
from .main import main as main

__all__ = ["build_parser", "main"]
