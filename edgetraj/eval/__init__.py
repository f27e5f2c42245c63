"""Metrics, kinematic baselines, safety metrics and figures, computed from predictions as
arrays. Torch-free: loading a torch checkpoint to predict is train/run_eval.py's job."""
