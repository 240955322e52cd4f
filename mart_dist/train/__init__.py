"""Retriever training: Bradley-Terry losses and the Ray Train job."""
