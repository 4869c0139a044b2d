"""Shared test settings: one torch thread, like CI, and SB3's style of tiny budgets."""

import torch as th

th.set_num_threads(1)
