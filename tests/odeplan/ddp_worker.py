"""Run by torchrun in test_ddp.py: distributed training steps, then this rank's weights.

usage: ddp_worker.py OUT STEPS [STOP_AT] [--resume]: train to STEPS (stop at STOP_AT, as an
interrupted run would), resuming from OUT/checkpoint with --resume."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).parent))
from test_train import make_trainer

out, steps = Path(sys.argv[1]), int(sys.argv[2])
stop_at = int(sys.argv[3]) if len(sys.argv) > 3 and sys.argv[3].isdigit() else steps
trainer = make_trainer(out, steps=steps, checkpoint_every=stop_at)
if "--resume" in sys.argv:
    trainer.resume(out / "checkpoint")
if stop_at < steps:  # the first half of an interrupted run: train to stop_at, checkpoint there
    trainer.config = type(trainer.config)(**{**trainer.config.__dict__, "steps": stop_at})
trainer.run(progress=False)
rank = int(os.environ["RANK"])
save_file({k: v.contiguous() for k, v in trainer.model.state_dict().items()}, str(out / f"rank{rank}.safetensors"))
dist.barrier()
dist.destroy_process_group()
torch.set_num_threads(1)
