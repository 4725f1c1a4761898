"""Evaluation (Sec. 7): relit comparisons, Table 2 against re-implemented baselines, ablations; ``diffcap eval``.

Reads the truth (performer run / training-set truth of held-out frames) for comparisons only.
"""
