"""Batches for the training loop: a background thread (default) or DataLoader worker processes.

On a 2-core machine a busy worker *process* stalls the trainer's OpenMP threads (see
platform notes), so the default is one prefetch thread: reading a batch is positioned
file reads and numpy copies, which release the GIL. Images stay uint8 until the model.
Every batch is ``sampler.batch(step, ...)``, a pure function of the step, so the stream
after a resume is the stream an uninterrupted run would have seen.
"""

from __future__ import annotations

import queue
import threading

import torch

from baku.data.sampler import WindowSampler


def to_torch(batch) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v) for k, v in batch.as_dict().items()}


class _StepDataset(torch.utils.data.Dataset):
    def __init__(self, sampler: WindowSampler, start: int, stop: int, batch_size: int, rank: int, world: int):
        self.sampler, self.start, self.stop = sampler, start, stop
        self.bs, self.rank, self.world = batch_size, rank, world

    def __len__(self):
        return self.stop - self.start

    def __getitem__(self, i):
        return to_torch(self.sampler.batch(self.start + i, self.bs, self.rank, self.world))


def _worker_init(_):
    torch.set_num_threads(1)


class BatchStream:
    """Iterates batches for steps ``start … stop-1``; ``wait_s`` accumulates time spent blocked."""

    def __init__(self, sampler: WindowSampler, start: int, stop: int, batch_size: int, rank: int = 0,
                 world: int = 1, num_workers: int = 0, prefetch: int = 4, pin: bool = False):
        self.wait_s = 0.0
        self._thread = None
        if num_workers > 0:
            ds = _StepDataset(sampler, start, stop, batch_size, rank, world)
            self._it = iter(torch.utils.data.DataLoader(
                ds, batch_size=None, shuffle=False, num_workers=num_workers, pin_memory=pin,
                prefetch_factor=max(1, prefetch // num_workers), worker_init_fn=_worker_init,
                persistent_workers=False))
        else:
            self._q: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
            self._stop = threading.Event()

            def run():
                try:
                    for step in range(start, stop):
                        if self._stop.is_set():
                            return
                        b = to_torch(sampler.batch(step, batch_size, rank, world))
                        if pin:
                            b = {k: v.pin_memory() for k, v in b.items()}
                        self._q.put(b)
                except BaseException as e:  # surface loader errors in the training thread
                    self._q.put(e)

            self._thread = threading.Thread(target=run, daemon=True, name="baku-loader")
            self._thread.start()
            self._it = None

    def next(self) -> dict[str, torch.Tensor]:
        import time

        t0 = time.perf_counter()
        if self._it is not None:
            b = next(self._it)
        else:
            b = self._q.get()
            if isinstance(b, BaseException):
                raise b
        self.wait_s += time.perf_counter() - t0
        return b

    def close(self) -> None:
        if self._thread is not None:
            self._stop.set()
            while self._thread.is_alive():
                try:
                    self._q.get_nowait()
                except queue.Empty:
                    self._thread.join(0.05)
