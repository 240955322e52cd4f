"""mart-dist: MART (MLLM as ReTriever) at cluster scale."""

__version__ = "0.1.0"
