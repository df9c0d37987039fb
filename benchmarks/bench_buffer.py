"""Cost of checkpointing the SAC replay buffer, by buffer size: it must grow linearly.

    python benchmarks/bench_buffer.py [--episodes 24] [--sizes 1250,2500,5000,10000]

A training run saves ``buffer.pt`` at every checkpoint (``--checkpoint-minutes``) and loads
it on ``--resume``, so a cost that grows faster than the buffer (a per-record pass over the
whole pool while packing it, say) stalls a long run at every checkpoint. The buffer is
filled as ``bench_sac_update.py`` fills it (``--episodes`` SAC episodes of the compact model,
16-step transitions, the privileged critic's view); larger sizes repeat those transitions
with every graph record copied, so that each is stored (and packed) on its own, as distinct
transitions are.

The table gives, per size, the seconds of ``state_dict`` (packing), of ``torch.save`` to a
temporary file, of ``torch.load(weights_only=True)`` plus ``load_state_dict`` (unpacking), the
file's size, and each total per 1,000 transitions next to the smallest size's, a ratio that
stays near 1 when the cost is linear.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from bench_sac_update import fill_buffer  # noqa: E402
from deepexplore.rl.buffer import GRAPH_FIELDS, ReplayBuffer  # noqa: E402


def grown(source: ReplayBuffer, size: int) -> ReplayBuffer:
    """A buffer of ``size`` transitions: ``source``'s in turn, each with its own graph records."""
    out = ReplayBuffer(size, n_step=source.n_step, gamma=source.gamma)
    items = list(source._items)
    for i in range(size):
        t = items[i % len(items)]
        if i % len(items) == 0 and i:  # a new repeat: fresh records, shared between transitions as in the source
            memo: dict[int, object] = {}
        if i >= len(items):
            t = t._replace(**{f: copy.deepcopy(getattr(t, f), memo) for f in GRAPH_FIELDS})
        out._items.append(t)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=24, help="SAC episodes that fill the source buffer")
    p.add_argument("--sizes", default="1250,2500,5000,10000", help="buffer sizes (transitions)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    source = fill_buffer(args.episodes, args.seed)
    print(f"source buffer: {len(source)} transitions from {args.episodes} episodes in "
          f"{time.perf_counter() - t0:.0f} s")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "buffer.pt"
        for size in (int(s) for s in args.sizes.split(",")):
            buf = grown(source, size)
            t = time.perf_counter()
            state = buf.state_dict()
            pack_s = time.perf_counter() - t
            t = time.perf_counter()
            torch.save({"buffer": state}, path)
            save_s = time.perf_counter() - t
            del state
            t = time.perf_counter()
            back = ReplayBuffer(size)
            back.load_state_dict(torch.load(path, weights_only=True)["buffer"])
            load_s = time.perf_counter() - t
            if len(back) != size:
                raise SystemExit(f"restored {len(back)} transitions of {size}")
            rows.append((size, pack_s, save_s, load_s, path.stat().st_size / 1e6))
    base = (rows[0][1] + rows[0][2] + rows[0][3]) / rows[0][0]
    print(f"\n{'transitions':>11} {'pack s':>8} {'save s':>8} {'load s':>8} {'MB':>8} {'s per 1k':>9} "
          f"{'x smallest':>10}")
    for size, pack_s, save_s, load_s, mb in rows:
        per = (pack_s + save_s + load_s) / size
        print(f"{size:>11} {pack_s:>8.2f} {save_s:>8.2f} {load_s:>8.2f} {mb:>8.1f} {1000 * per:>9.3f} "
              f"{per / base:>10.2f}")


if __name__ == "__main__":
    main()
