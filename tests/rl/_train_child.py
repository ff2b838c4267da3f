"""Child process for the resume test: trains with checkpoints, then hangs until killed.

usage: python -m tests.rl._train_child CHECKPOINT_DIR HANG_AT_STEP
"""

import sys
import time

import torch

from cds.rl import train_offline
from tests.rl._helpers import make_transitions
from tests.rl.test_checkpoint import CHECKPOINT_EVERY, resume_config


def main() -> None:
    ckpt_dir, hang_at = sys.argv[1], int(sys.argv[2])
    torch.set_num_threads(1)

    def progress(step, total, info):
        if step >= hang_at:
            time.sleep(3600)  # simulate a machine that dies mid-run: the parent SIGKILLs us here

    train_offline(
        make_transitions(),
        resume_config(),
        checkpoint_dir=ckpt_dir,
        checkpoint_every=CHECKPOINT_EVERY,
        progress=progress,
        progress_every=1,
        n_actions=4,
    )


if __name__ == "__main__":
    main()
