import os

import torch

# Two cores on CI: keep each test process to one intra-op thread so that parallel workers do not oversubscribe.
torch.set_num_threads(1)
os.environ.setdefault("MPLBACKEND", "Agg")
