"""Stage 2, the torch side: the CNN-LSTM (model.py), the training loop and checkpoints
(loop.py), the Table 3 grid (ablate.py), evaluation of a trained run (run_eval.py) and the
eager-torch bench runner (torch_bench.py)."""
