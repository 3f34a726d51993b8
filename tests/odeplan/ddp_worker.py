"""Run by torchrun in test_ddp.py: a few distributed training steps, then this rank's weights."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).parent))
from test_train import make_trainer

out = Path(sys.argv[1])
trainer = make_trainer(out, steps=5)
trainer.run(progress=False)
rank = int(os.environ["RANK"])
save_file({k: v.contiguous() for k, v in trainer.model.state_dict().items()}, str(out / f"rank{rank}.safetensors"))
dist.barrier()
dist.destroy_process_group()
torch.set_num_threads(1)
