"""What every loss returns (supervised.py, selfsupervised.py): the total, its terms and the points counted."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class LossOutput:
    total: torch.Tensor                 # scalar to back-propagate
    terms: dict[str, torch.Tensor]      # each term reduced over the batch the same way (detached)
    num_points: int                     # supervised points in the batch
