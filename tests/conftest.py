"""Test-session settings shared by every test file."""

import torch

# The models here are small: with several intra-op threads, a loaded 2-core machine spends most of
# a forward pass synchronising (a 128-wide attention layer measured 40 ms/step with 2 threads under
# load, 2 ms with 1). One thread keeps the suite fast and its timings steady.
torch.set_num_threads(1)
