"""Aggregated selective match kernels: the inverted file scores exactly what the kernel says, a
set's size and its bursts do not inflate its score, removal is as if never added."""

import numpy as np
import pytest

from mart_dist.retrieval.stage1.asmk import (
    Codebook,
    InvertedFile,
    KernelSettings,
    aggregate,
    hamming_similarity,
    pack_signs,
    selective,
)

D = 32


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def homes():
    """40 homes of 12 looks each; a trajectory sees some of its home's looks, with noise."""
    rng = np.random.default_rng(0)
    looks = _unit(rng.normal(size=(40, 12, D)))

    def draw(h, n, seed):
        r = np.random.default_rng(seed)
        return _unit(looks[h, r.integers(0, 12, n)] + 0.08 * r.normal(size=(n, D)))

    return draw


@pytest.fixture(scope="module")
def codebook(homes):
    return Codebook.train(np.concatenate([homes(h, 100, h) for h in range(40)]), 48)


def _kernel(x, y, cb, weights, s: KernelSettings):
    """K(X, Y) from the formula, item against item (no inverted file)."""
    wx, vx = aggregate(x, cb, s.multiple_assignment)
    wy, vy = aggregate(y, cb)
    common = {w: i for i, w in enumerate(wy)}
    total = sum(
        weights[w] * selective(np.array([vx[i] @ vy[common[w]]]), s.alpha, s.tau)[0] for i, w in enumerate(wx) if w in common
    )
    return total / np.sqrt(weights[wx].sum() * weights[wy].sum())


@pytest.mark.parametrize(
    "settings", [KernelSettings(words=48), KernelSettings(words=48, alpha=1.0, tau=0.2, multiple_assignment=2)]
)
def test_the_inverted_file_scores_every_item_by_the_kernel(homes, codebook, settings):
    ivf = InvertedFile(codebook, settings)
    items = [homes(h % 40, 10 + 7 * h, 1000 + h) for h in range(60)]
    ivf.add([f"t{i}" for i in range(60)], items)
    query = homes(3, 16, 7)
    got = ivf.scores(query)
    want = [_kernel(query, x, codebook, ivf.weights, settings) for x in items]
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-6)  # residuals kept as float16
    assert ivf.search(query, 1)[0][0] in {f"t{i}" for i in range(60) if i % 40 == 3}


def test_a_set_s_size_and_its_bursts_do_not_inflate_its_score(homes, codebook):
    """Late interaction can only grow when a set grows; the normalised kernel does not: the same
    trajectory with 20x the views of other looks scores lower, and each view repeated 10 times
    (a burst) scores the same."""
    settings = KernelSettings(words=48, idf=False)
    query, right = homes(5, 16, 1), homes(5, 24, 2)
    long = np.concatenate([right, *(homes(h, 24, 100 + h) for h in range(20, 40))])
    burst = np.repeat(right, 10, axis=0)
    ivf = InvertedFile(codebook, settings)
    ivf.add(["right", "long", "burst"], [right, long, burst])
    s = dict(zip(ivf.groups, ivf.scores(query)))
    assert s["long"] < 0.5 * s["right"] and s["burst"] == pytest.approx(s["right"], rel=1e-3)
    late = {k: float((query @ v.T).max(1).mean()) for k, v in (("right", right), ("long", long))}
    assert late["long"] >= late["right"]  # what the kernel is for


def test_removal_is_as_if_never_added_and_a_group_takes_its_best_item(homes, codebook):
    settings = KernelSettings(words=48)
    items = {f"t{i}": homes(i % 40, 30, 2000 + i) for i in range(50)}
    ivf = InvertedFile(codebook, settings)
    ivf.add(list(items), list(items.values()))
    gone = {"t3", "t17", "t44"}
    ivf.remove(gone)
    fresh = InvertedFile(codebook, settings)
    kept = [k for k in items if k not in gone]
    fresh.add(kept, [items[k] for k in kept])
    query = homes(17, 16, 9)
    got, want = ivf.search(query, 10), fresh.search(query, 10)
    assert [g for g, _ in got] == [g for g, _ in want]
    np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=1e-9)
    assert len(ivf) == 47 and not {g for g, _ in ivf.search(query, 50)} & gone
    with pytest.raises(ValueError, match="were removed"):
        ivf.add(["t3"], [items["t3"]])
    with pytest.raises(ValueError, match="no such trajectories"):
        ivf.remove({"nope"})
    images = InvertedFile(codebook, settings)  # unit image: two items of one trajectory
    images.add(["a", "a", "b"], [items["t1"], items["t17"], items["t2"]])
    alone = InvertedFile(codebook, settings)
    alone.add(["a1", "a17", "b"], [items["t1"], items["t17"], items["t2"]])
    by_item = dict(alone.search(query, 3))
    assert dict(images.search(query, 2))["a"] == pytest.approx(max(by_item["a1"], by_item["a17"]), rel=1e-9)


def test_binarised_residuals_compare_by_hamming_distance(homes, codebook):
    rng = np.random.default_rng(3)
    r = rng.normal(size=(20, D)).astype(np.float32)
    q = rng.normal(size=D).astype(np.float32)
    bits = np.unpackbits(pack_signs(r), axis=1)[:, :D]
    want = 1 - 2 * (bits != (q > 0)).sum(1) / D
    np.testing.assert_allclose(hamming_similarity(pack_signs(r), pack_signs(q[None])[0], D), want)
    files = {b: InvertedFile(codebook, KernelSettings(words=48, binary=b)) for b in (True, False)}
    for ivf in files.values():
        ivf.add([f"t{h}" for h in range(40)], [homes(h, 30, 3000 + h) for h in range(40)])
    assert files[True].search(homes(11, 16, 4), 1)[0][0] == "t11"
    assert files[True].bytes_per_group() < files[False].bytes_per_group() / 4


def test_items_aggregated_once_score_as_items_added_whole(homes, codebook):
    """A repeated trajectory (the speed bench's growth to 10^6) reuses its aggregates: the same
    scores as adding its descriptors again, and the removed one stays removed."""
    items = [homes(h, 20 + h, 500 + h) for h in range(12)]
    whole, once = InvertedFile(codebook), InvertedFile(codebook)
    whole.add([f"t{i}" for i in range(12)], items)
    once.add_aggregated([f"t{i}" for i in range(12)], [aggregate(x, codebook) for x in items])
    query = homes(5, 16, 9)
    np.testing.assert_array_equal(whole.scores(query), once.scores(query))
    once.remove({"t5"})
    with pytest.raises(ValueError, match="removed"):
        once.add_aggregated(["t5"], [aggregate(items[5], codebook)])
    assert once.search(query, 12)[0][0] != "t5"
