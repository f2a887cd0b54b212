"""Dynamic batching of the 2D encoder across concurrent callers (Triton's idea).

The server steps each session on a worker thread, one frame of a session at a time. When
several sessions' frames reach the encoder together, one forward over their stacked images
costs less than one forward each on a GPU (and, at best, a little less on a CPU). A caller
that finds no open batch of its input size opens one and waits up to ``wait_s`` for others
to join (never longer: a lone session pays at most that); a batch that reaches
``max_batch`` runs at once. Every caller gets its own row of the output, so a session's
frames are neither reordered nor mixed: a session has one call in flight at a time.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import torch

EncoderRun = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class _Batch:
    """The inputs that joined one forward, and its outcome."""

    def __init__(self) -> None:
        self.rgb: list[torch.Tensor] = []
        self.depth: list[torch.Tensor] = []
        self.full = threading.Event()  # max_batch reached: the opener runs it now
        self.done = threading.Event()
        self.output: torch.Tensor | None = None
        self.error: BaseException | None = None


class EncoderBatcher:
    """``run`` (a (B, 3, h, w) RGB and (B, D, h, w) depth -> (B, C, h', w') features),
    called by any number of threads with batches of one, run on batches of up to
    ``max_batch`` that waited at most ``wait_s`` seconds for company."""

    def __init__(self, run: EncoderRun, max_batch: int, wait_s: float) -> None:
        if max_batch < 1 or not wait_s >= 0:
            raise ValueError(f"max_batch must be >= 1 and wait_s >= 0, got {max_batch}, "
                             f"{wait_s}")
        self.run, self.max_batch, self.wait_s = run, max_batch, wait_s
        self._lock = threading.Lock()
        self._open: dict[tuple, _Batch] = {}  # input size -> the batch still taking inputs
        self.inputs = self.forwards = 0  # frames encoded, forwards run: inputs / forwards

    def __call__(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """(1, 3, h, w), (1, D, h, w) -> (1, C, h', w'), as ``run`` would answer alone."""
        key = (tuple(rgb.shape), tuple(depth.shape), rgb.dtype, rgb.device)
        with self._lock:
            batch = self._open.get(key)
            opener = batch is None
            if opener:
                batch = self._open[key] = _Batch()
            row = len(batch.rgb)
            batch.rgb.append(rgb)
            batch.depth.append(depth)
            if len(batch.rgb) >= self.max_batch:
                del self._open[key]
                batch.full.set()
        if opener:
            self._run(key, batch)
        else:
            batch.done.wait()
        if batch.error is not None:
            raise batch.error
        return batch.output[row:row + 1]

    def _run(self, key: tuple, batch: _Batch) -> None:
        batch.full.wait(self.wait_s)
        with self._lock:
            if self._open.get(key) is batch:
                del self._open[key]  # nobody joins after this
        try:
            stacked = (batch.rgb[0], batch.depth[0]) if len(batch.rgb) == 1 else \
                (torch.cat(batch.rgb), torch.cat(batch.depth))
            batch.output = self.run(*stacked)
            with self._lock:  # batches of other sizes finish on other threads
                self.inputs, self.forwards = self.inputs + len(batch.rgb), self.forwards + 1
        except BaseException as err:  # every caller of the batch sees the error
            batch.error = err
        finally:
            batch.done.set()
