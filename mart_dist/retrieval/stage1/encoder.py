"""Stage 1 of retrieval: a small learned image encoder that tells which home the agent is in.

Every image is cut into views of ``view_px`` pixels (a panorama of four headings gives four
views; an egocentric frame is one view), and each view becomes one L2-normalised vector. A
query is the set of its o_1 views; a memory trajectory is the set of views of the images it
holds (``images``: its start panorama and every milestone by default). A query scores a
trajectory by late interaction over views::

    s(q, r) = 1/|q| * sum_{a in q} max_{b in r} <e_a, e_b>

so the score is high when every heading of the start room is seen somewhere in the reference.
The memory is embedded once; a query then costs one small matrix product per trajectory.

Pretraining (:func:`info_nce`) is contrastive over a whole batch of generated homes: each query
is scored against every reference in the batch, the same-scene one is the positive, the rest
(other homes, hard negatives included) are negatives. That is what a within-task
Bradley-Terry loss never does, and why a candidate-only prior (a hub) cannot win here.

Learned from pixels only: no colour, object or layout features are computed by hand.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ...errors import InputError
from ...images import decode_png, image_key
from ...records import Trajectory

WEIGHTS_FILE, META_FILE = "scene_encoder.safetensors", "scene_encoder.json"


@dataclass(frozen=True)
class EncoderShape:
    """The network's shape (part of the config hash that names a trained encoder)."""

    view_px: int = 56
    patch: int = 4  # the first convolution's kernel and stride: half a grid tile at 8 px per tile
    channels: tuple[int, ...] = (32, 64, 128)
    dim: int = 64
    regions: int = 1  # the last feature map is pooled over a regions x regions grid: that many squared vectors per view


class ViewEncoder(nn.Module):
    """Patchify convolution, two 3x3 convolutions (the last with stride 2), then mean- and
    max-pooling over positions, a linear map and L2 normalisation: one vector per view, or with
    ``regions`` g > 1 one per cell of a g x g grid over the view (:attr:`per_view` = g^2 local
    descriptors, so that a part of a view, a room seen through a door, can match on its own)."""

    def __init__(self, shape: EncoderShape = EncoderShape()):
        super().__init__()
        c1, c2, c3 = shape.channels
        self.shape = shape
        # batch norm keeps views apart from the first step: without it most views look alike
        # (grey walls, black unseen cells) and the embeddings start, and stay, collapsed
        self.convs = nn.Sequential(
            nn.Conv2d(3, c1, shape.patch, stride=shape.patch),
            nn.BatchNorm2d(c1),
            nn.GELU(),
            nn.Conv2d(c1, c2, 3, padding=1),
            nn.BatchNorm2d(c2),
            nn.GELU(),
            nn.Conv2d(c2, c3, 3, stride=2, padding=1),
            nn.BatchNorm2d(c3),
            nn.GELU(),
        )
        self.norm = nn.BatchNorm1d(2 * c3)
        self.proj = nn.Linear(2 * c3, shape.dim, bias=False)  # a bias can outgrow the features: one vector for every view

    @property
    def per_view(self) -> int:
        return self.shape.regions**2

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float (N * per_view, dim), unit norm, a view's vectors together."""
        x = views.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)
        h = self.convs(x)
        g = self.shape.regions
        if g == 1:
            h = h.flatten(2)
            pooled = torch.cat([h.mean(-1), h.amax(-1)], dim=-1)
        else:
            cells = torch.cat([F.adaptive_avg_pool2d(h, g), F.adaptive_max_pool2d(h, g)], dim=1)
            pooled = cells.flatten(2).transpose(1, 2).reshape(-1, cells.shape[1])
        return F.normalize(self.proj(self.norm(pooled)), dim=-1)


def split_views(image: np.ndarray, view_px: int) -> list[np.ndarray]:
    """An image whose sides are multiples of ``view_px`` -> its tiles, row by row."""
    h, w = image.shape[:2]
    if h % view_px or w % view_px:
        raise InputError(f"scene encoder: an image of {w}x{h} px is not made of {view_px}-px views (encoder.view_px)")
    return [image[y : y + view_px, x : x + view_px] for y in range(0, h, view_px) for x in range(0, w, view_px)]


IMAGE_SETS = ("first", "milestones2", "milestones", "all")


def image_indices(traj: Trajectory, images: str) -> list[int]:
    """Which of a trajectory's step images stage 1 sees. first: the start image (what RAP compares);
    milestones2: the start and the first 2 milestone images after it (what MART's prompt holds);
    milestones: the start and every milestone; all: every step."""
    if images == "first":
        return [0]
    if images == "all":
        return list(range(len(traj.steps)))
    kept = sorted({0, *(m.step_index for m in traj.abstraction)})
    return kept[:3] if images == "milestones2" else kept


def trajectory_views(traj: Trajectory, images: str, view_px: int) -> np.ndarray:
    out = []
    for i in image_indices(traj, images):
        if traj.steps[i].image is None:
            raise InputError(f"scene encoder: trajectory {traj.traj_id} step {i} has no image (build-memory store_images: true)")
        out.extend(split_views(decode_png(traj.steps[i].image), view_px))
    return np.stack(out)


def pad_sets(sets: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Variable-size view sets (n_i, D) -> (B, max n, D) and a boolean mask of real views."""
    n = max(s.shape[0] for s in sets)
    out = sets[0].new_zeros(len(sets), n, sets[0].shape[1])
    mask = torch.zeros(len(sets), n, dtype=torch.bool)
    for i, s in enumerate(sets):
        out[i, : s.shape[0]], mask[i, : s.shape[0]] = s, True
    return out, mask


def late_interaction(q: torch.Tensor, qmask: torch.Tensor, r: torch.Tensor, rmask: torch.Tensor) -> torch.Tensor:
    """(Bq, nq, D), (Br, nr, D) with masks -> (Bq, Br): mean over query views of the best match."""
    sim = torch.einsum("ard,bsd->abrs", q, r)
    sim = sim.masked_fill(~rmask[None, :, None, :], -2.0).amax(-1)
    w = qmask.float()[:, None, :]
    return (sim * w).sum(-1) / w.sum(-1).clamp(min=1.0)


MIN_PRODUCT_COLUMNS = 64


def set_scores(q: torch.Tensor, sets: list[torch.Tensor]) -> np.ndarray:
    """One query's (nq, D) views against variable-size sets (n_i, D) -> (len(sets),) float64:
    :func:`late_interaction` without padding (one product over the sets' views back to back, a
    maximum per set). The same numbers, bit for bit (tests hold it), at a quarter of the work on
    a memory whose sets run from 45 to 1,260 views; the padded form stays for batches of queries
    and for training, which needs its gradients.

    A set's score must not depend on the sets scored with it (callers memoise per trajectory):
    BLAS computes a product of under a few dozen columns another way, with other rounding, so
    a short product is widened with zero rows that no set owns."""
    if not sets:
        return np.zeros(0)
    return mean_of_maxima(set_maxima(q, sets))


def mean_of_maxima(maxima: torch.Tensor) -> np.ndarray:
    """:func:`set_maxima`'s rows averaged over the query's views: each set's score, float64."""
    return (maxima.sum(-1) / float(maxima.shape[1])).double().numpy()


def step_room(traj: Trajectory, i: int) -> tuple:
    """The room step i's image shows (the generator's facts in the step's meta; () if none)."""
    return tuple(traj.steps[i].meta.get("room") or ())


def set_maxima(q: torch.Tensor, sets: list[torch.Tensor]) -> torch.Tensor:
    """(len(sets), nq): each query view's best match in each set (:func:`set_scores` averages it;
    a union of sets takes its maximum over them)."""
    if any(s.shape[0] == 0 for s in sets):  # reduceat would hand an empty set its neighbour's view
        raise ValueError("set_scores: a view set is empty")
    starts = np.cumsum([0] + [s.shape[0] for s in sets[:-1]])
    views = torch.cat(sets)
    n = views.shape[0]
    if n < MIN_PRODUCT_COLUMNS:
        views = torch.cat([views, views.new_zeros(MIN_PRODUCT_COLUMNS - n, views.shape[1])])
    sim = (q @ views.T).numpy()[:, :n]
    return torch.from_numpy(np.ascontiguousarray(np.maximum.reduceat(sim, starts, axis=1).T))


def info_nce(scores: torch.Tensor, tau: float) -> torch.Tensor:
    """Cross-entropy of query i against all references of the batch, reference i the positive:
    -1/B * sum_i log softmax_j(s_ij / tau)_i. Columns beyond B are extra (hard) negatives."""
    return F.cross_entropy(scores / tau, torch.arange(scores.shape[0]))


def config_hash(config: dict) -> str:
    """The identity of a trained encoder: its pretraining config (seed included)."""
    return hashlib.blake2b(json.dumps(config, sort_keys=True).encode(), digest_size=8).hexdigest()


def save_encoder(model: ViewEncoder, path: Path, config: dict, history: list[dict]) -> None:
    from safetensors.torch import save_file

    path.mkdir(parents=True, exist_ok=True)
    tmp = path / (WEIGHTS_FILE + ".tmp")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp))
    tmp.replace(path / WEIGHTS_FILE)
    meta = {"config_hash": config_hash(config), "config": config, "shape": model.shape.__dict__, "history": history}
    (path / META_FILE).write_text(json.dumps(meta, indent=2, default=list))


def encoder_meta(path: Path) -> tuple[EncoderShape, dict]:
    """A trained encoder's shape and metadata (its JSON), without its weights."""
    meta_path = Path(path) / META_FILE
    if not meta_path.exists():
        raise InputError(f"{meta_path}: no trained scene encoder here (run `mart pretrain-scene-encoder`)")
    meta = json.loads(meta_path.read_text())
    return EncoderShape(**{**meta["shape"], "channels": tuple(meta["shape"]["channels"])}), meta


def load_encoder(path: Path) -> tuple[ViewEncoder, dict]:
    from safetensors.torch import load_file

    shape, meta = encoder_meta(path)
    model = ViewEncoder(shape)
    model.load_state_dict(load_file(str(Path(path) / WEIGHTS_FILE)))
    return model.eval(), meta


def load_stage1(path: Path, images: str | None = None) -> SceneEmbedder:
    """A trained encoder's embedder, seeing the images it was trained with unless told otherwise."""
    model, meta = load_encoder(path)
    return SceneEmbedder(model, images or meta["config"]["images"])


class Stage1Prior:
    """Stage 1's logit ``s1(o_1, r) / tau`` per reference (``tau``: the encoder's InfoNCE
    temperature, so the logits are on the scale its pretraining softmax used): the term that a
    scorer trained with ``model.stage1_prior`` adds to its score. The encoder sees the images it
    was pretrained with."""

    def __init__(self, path: Path):
        model, meta = load_encoder(path)
        self.path, self.encoder_hash = Path(path), meta["config_hash"]
        self.tau = float(meta["config"]["tau"])
        self.embedder = SceneEmbedder(model, meta["config"]["images"])

    def logits(self, image: np.ndarray | None, memory: list[Trajectory]) -> np.ndarray:
        if image is None:
            raise InputError("model.stage1_prior: the scene encoder needs the query's o_1 image")
        return self.embedder.scores(image, memory) / self.tau


def stage1_prior(cfg) -> Stage1Prior | None:
    """A TrainRetrieverConfig's prior (None without ``model.stage1_prior``)."""
    return Stage1Prior(cfg.scene_encoder) if cfg.model.stage1_prior else None


def _missing(cache: dict[int, tuple], trajectories: list[Trajectory]) -> list[Trajectory]:
    """The trajectories a cache keyed by object id (each entry holding its object, so no id is
    reused while it is kept) does not hold yet."""
    return [t for t in trajectories if cache.get(id(t), (None,))[0] is not t]


class SceneEmbedder:
    """Embeds views with a (trained or untrained) encoder, without gradients; memoises the
    memory's view sets by trajectory object, so a memory is embedded once, and the last query's
    views with their score per trajectory: every method and protocol of a query scores the same
    o_1, against candidate sets that differ by a trajectory or two (or a re-ranker's top-k)."""

    def __init__(self, model: ViewEncoder, images: str = "milestones", batch: int = 256):
        if images not in IMAGE_SETS:
            raise InputError(f"scene encoder: images must be one of {IMAGE_SETS}, got {images!r}")
        self.model, self.images, self.batch = model.eval(), images, batch
        self._memory: dict[int, tuple[Trajectory, torch.Tensor]] = {}
        self._query: tuple[str, torch.Tensor] | None = None
        self._scored: tuple[torch.Tensor | None, dict[int, tuple[Trajectory, float]]] = (None, {})

    @torch.no_grad()
    def embed(self, views: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(views))
        return torch.cat([self.model(t[i : i + self.batch]) for i in range(0, len(t), self.batch)])

    def embed_sets(self, view_sets: list[np.ndarray]) -> list[torch.Tensor]:
        """Several sets of views (e.g. trajectories') embedded in one pass, split back per set."""
        emb = self.embed(np.concatenate(view_sets))
        return list(emb.split([len(v) * self.model.per_view for v in view_sets]))

    def query(self, image: np.ndarray) -> torch.Tensor:
        key = image_key(image)
        if self._query is None or self._query[0] != key:
            self._query = (key, self.embed(np.stack(split_views(image, self.model.shape.view_px))))
        return self._query[1]

    def memory(self, memory: list[Trajectory]) -> list[torch.Tensor]:
        todo = _missing(self._memory, memory)
        if todo:
            emb = self.embed_sets([trajectory_views(t, self.images, self.model.shape.view_px) for t in todo])
            self._memory.update({id(t): (t, e) for t, e in zip(todo, emb)})
        return [self._memory[id(t)][1] for t in memory]

    def scores(self, image: np.ndarray, memory: list[Trajectory]) -> np.ndarray:
        return self.view_scores(self.query(image), memory)

    def view_scores(self, views: torch.Tensor, memory: list[Trajectory]) -> np.ndarray:
        """:meth:`scores` for a query already cut into embedded views; a trajectory already scored
        for these views (the same tensor) is not scored again."""
        if self._scored[0] is not views:
            self._scored = (views, {})
        done = self._scored[1]
        todo = _missing(done, memory)
        if todo:
            done.update({id(t): (t, s) for t, s in zip(todo, set_scores(views, self.memory(todo)))})
        return np.array([done[id(t)][1] for t in memory], dtype=np.float64)


class SceneEncoderRetriever:
    """Stage 1 alone ("Scene encoder" in the tables): the memory ranked by late interaction
    between o_1's views and each trajectory's views; no interaction data.

    With a memory index (:mod:`.index`) and a memory larger than ``candidates``, the index picks
    the ``candidates`` trajectories to score and the ranking holds only those; a memory of at most
    ``candidates`` is scored whole, so there the index changes nothing."""

    name = "Scene encoder"

    def __init__(self, embedder: SceneEmbedder, index=None, candidates: int = 256):
        self.embedder, self.index, self.candidates = embedder, index, candidates

    def rank(self, query, memory: list[Trajectory]):
        from ..ranking import ranked

        if query.image is None:
            raise InputError("the scene encoder needs the query's o_1 image")
        views = self.embedder.query(query.image)  # once: for the shortlist and for the scores
        memory = self.shortlist(views.numpy(), memory)
        return ranked([t.traj_id for t in memory], self.embedder.view_scores(views, memory))

    def shortlist(self, views: np.ndarray, memory: list[Trajectory]) -> list[Trajectory]:
        """The trajectories of ``memory`` to score: all of them, or the index's ``candidates`` best."""
        if self.index is None or len(memory) <= self.candidates:
            return memory
        by_id = {t.traj_id: t for t in memory}
        excluded = {i for i in self.index.ids if i not in by_id}  # e.g. the task's own (novel_task)
        return [by_id[i] for i, _ in self.index.search(views, self.candidates, excluded)]
