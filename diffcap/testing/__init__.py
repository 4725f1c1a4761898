"""Helpers that only tests and benchmarks import (test scenes and renders); never the pipeline."""
