"""On-the-fly synthetic batches for the trainer (torch tensors, no files).

Sample j of a stream is generate(seed, j): a run that resumes at step s with batch B
continues with samples s*B, s*B+1, ... exactly as if it had not stopped.
"""
import numpy as np
import torch

from .scene import generate


class SynthStream:
    def __init__(self, seed=0, width=256, height=192, batch=4, **cfg):
        self.seed = int(seed)
        self.batch = int(batch)
        self.cfg = dict(cfg, width=int(width), height=int(height))

    def sample(self, index):
        r = generate(self.seed, index, **self.cfg)
        left = np.round(r["left"]).transpose(2, 0, 1)   # 8-bit like a real camera
        right = np.round(r["right"]).transpose(2, 0, 1)
        return left, right, r["disp"][None], r["nocc"][None]

    def batch_at(self, step):
        """(left, right, disp, valid, nocc): (B,3,H,W) 0..255, (B,1,H,W) x3, float32."""
        items = [self.sample(step * self.batch + i) for i in range(self.batch)]
        left, right, disp, nocc = (np.stack(x) for x in zip(*items))
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        valid = np.isfinite(disp)
        return t(left), t(right), t(np.where(valid, disp, 0)), t(valid), t(nocc)


class SynthDataset(torch.utils.data.Dataset):
    """Map-style dataset (index -> left, right, disp, valid, nocc) for DataLoader users."""

    def __init__(self, length, seed=0, width=256, height=192, **cfg):
        self.length = int(length)
        self.stream = SynthStream(seed, width, height, 1, **cfg)

    def __len__(self):
        return self.length

    def __getitem__(self, i):
        left, right, disp, nocc = self.stream.sample(i)
        f = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        return f(left), f(right), f(disp), f(np.isfinite(disp)), f(nocc)
