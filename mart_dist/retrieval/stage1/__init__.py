"""Stage 1 of retrieval: which home the agent is in, from its first observation.

``encoder`` (the view encoder and its late interaction), ``view_store`` (every trajectory's view
descriptors on disk, scored exactly chunk by chunk) and ``index`` (the memory index that serves
stage 1's candidates to evaluate and collection). The re-ranker and the retrievers that compose
both stages live one level up, in :mod:`mart_dist.retrieval`.
"""
