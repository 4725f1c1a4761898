"""Applications of a trained asset (Sec. 6): video-driven assets, cross-identity retargeting, editing."""
