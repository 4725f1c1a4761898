"""The neural physically-based facial asset (Sec. 5): three VAEs, the mapping MLP, staged training."""
