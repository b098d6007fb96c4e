"""sim.noise.NoiseBuffer: a compiled kernel's view of one noise stream.

Specification: the values read, in order, are the rng's own stream, whatever the sizes of the refills
and of the reads between them (numpy's Generator draws the same values one by one or in blocks); a
refill draws at least what was asked, and twice the previous refill up to MAX_BLOCK, so that a long run
refills rarely.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.noise import BLOCK, MAX_BLOCK, NoiseBuffer


@pytest.mark.parametrize("kind", ["normal", "uniform"])
@pytest.mark.parametrize("seed", range(5))
def test_what_a_kernel_reads_is_the_rngs_own_stream_whatever_the_refills(kind: str, seed: int) -> None:
    plan = np.random.default_rng(100 + seed)
    buf = NoiseBuffer(np.random.default_rng(seed), kind)
    read: list[np.ndarray] = []
    for _ in range(60):
        need = int(plan.integers(0, 3 * MAX_BLOCK // 2))
        buf.ensure(need)
        c = int(buf.cursor[0])
        assert buf.buf.shape[0] - c >= need
        take = int(plan.integers(0, need + 1))
        read.append(buf.buf[c:c + take].copy())  # as the kernel reads: from the cursor, then moves it
        buf.cursor[0] = c + take
    got = np.concatenate(read)
    ref = np.random.default_rng(seed)
    want = ref.standard_normal(got.size) if kind == "normal" else ref.uniform(-1.0, 1.0, got.size)
    assert np.array_equal(got, want)


def test_refills_double_up_to_max_block_and_no_further() -> None:
    buf = NoiseBuffer(np.random.default_rng(0), "normal")
    sizes = []
    for _ in range(12):
        before = buf.buf.shape[0] - int(buf.cursor[0])
        buf.ensure(before + 1)  # one value more than is left: a refill
        sizes.append(buf.buf.shape[0] - before)
        buf.cursor[0] = buf.buf.shape[0]  # all read
    assert sizes[0] == BLOCK
    assert all(b == min(2 * a, MAX_BLOCK) for a, b in zip(sizes, sizes[1:])), sizes
    assert sizes[-1] == MAX_BLOCK
