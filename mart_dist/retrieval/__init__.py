"""The MLLM retriever: prompts, LLaVA-family backbones with a Bradley-Terry score head, baselines."""
