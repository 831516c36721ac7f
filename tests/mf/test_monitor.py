"""Convergence plumbing of train_posenet: Loader(start_batch) continues the batch sequence, the warm-up cosine
learning rate, the plateau criterion, the convergence number and the curves PNG."""

import numpy as np
import pytest

from mf import monitor as mon
from mf import data as mdata
from mf import learning


def _batches(start, n):
    ld = mdata.Loader(10, lambda i, rng: {"i": np.asarray(i), "u": rng.uniform()}, 3, seed=4, epochs=None,
                      num_threads=2, start_batch=start)
    out = []
    for b in ld:
        out.append(b)
        if len(out) == n:
            break
    ld.close()
    return out


def test_loader_start_batch_continues_the_sequence():
    full, resumed = _batches(0, 8), _batches(5, 3)  # 3 batches per epoch: batch 5 is in epoch 1
    for a, b in zip(full[5:], resumed):
        np.testing.assert_array_equal(a["i"], b["i"])
        np.testing.assert_array_equal(a["u"], b["u"])
    with pytest.raises(ValueError, match="start_batch must be >= 0"):
        mdata.Loader(10, lambda i, rng: {}, 3, start_batch=-1)


def test_warmup_cosine_learning_rate():
    lr = learning.make_lr(learning.OptimConfig(lr=1e-3, warmup_steps=10, decay_steps=110, end_lr_frac=0.01))
    assert float(lr(0)) == 0.0 and float(lr(5)) == pytest.approx(5e-4) and float(lr(10)) == pytest.approx(1e-3)
    assert float(lr(60)) == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5, rel=1e-5)  # half way: cos(pi / 2)
    assert float(lr(110)) == pytest.approx(1e-5, rel=1e-4) and float(lr(500)) == pytest.approx(1e-5, rel=1e-4)
    assert learning.make_lr(learning.OptimConfig(lr=1e-3)) == 1e-3
    with pytest.raises(ValueError, match="must exceed warmup_steps"):
        learning.make_lr(learning.OptimConfig(warmup_steps=10, decay_steps=5))


def test_plateau_convergence_and_plot(tmp_path):
    p = mon.Plateau(patience=2, min_delta=0.01)
    stops = [p.update(v, s) for s, v in enumerate([0.1, 0.3, 0.305, 0.309, 0.5])]
    assert stops == [False, False, False, True, False] and "no gain > 0.01 over the best 0.3000" in p.reason
    assert not any(mon.Plateau(patience=0).update(0.0, s) for s in range(5))
    # 11 records over steps 0..100: the last 20 % start at step 80 (value 0.8), the last is 1.0
    steps = np.arange(0, 101, 10)
    assert mon.convergence(steps, steps / 100) == pytest.approx(0.2)
    assert mon.convergence(steps, np.full(11, 0.4)) == 0.0 and mon.convergence([5], [1.0]) is None
    mon.plot_training(steps, 1 / (1 + steps), steps[::2], 1 / (2 + steps[::2]), steps[::2] / 100, tmp_path / "c.png")
    import imageio.v3 as iio

    img = iio.imread(tmp_path / "c.png")
    assert img.shape == (660, 900, 3) and (img != 255).any(axis=-1).mean() > 0.01
