"""Typed job configs: one YAML file per job, validated into pydantic objects before any work.

A bad file, an unknown key, a wrong type or an out-of-range value raises :class:`ConfigError`
whose message names the file, the field path and the offending value; the CLI turns it into a
non-zero exit, so nothing is written before the config is valid.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, TypeVar

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from .envs.ai2thor.settings import ThorSettings
from .envs.babyai.settings import BenchmarkConfig, FamilyWeights
from .envs.faults import FaultInjection
from .errors import InputError
from .methods import NAMES
from .strict import JUDGES_ONLY, Strict, identity_dump

__all__ = ["BenchmarkConfig", "FamilyWeights", "FaultInjection", "ThorSettings"]  # backend schemas, composed here


class ConfigError(InputError):
    """A config file that cannot be turned into a valid job config."""


_Strict = Strict


class RayConfig(_Strict):
    """Where Ray runs. ``address: null`` starts a local Ray with ``num_cpus`` unless RAY_ADDRESS is set."""

    address: str | None = None  # a cluster's address (ray://... or auto); null: RAY_ADDRESS, else a local Ray
    num_cpus: int = Field(2, ge=1)  # CPUs of the local Ray (ignored on a cluster)
    num_actors: int = Field(2, ge=1, le=10_000)  # simulator-holding actors (rollouts, planners)
    actor_num_cpus: float = Field(0.5, gt=0)  # CPUs Ray reserves per actor
    actor_num_gpus: float = Field(0.0, ge=0)  # e.g. 0.25 for AI2-THOR CloudRendering actors


class PlannerConfig(_Strict):
    max_steps: int = Field(256, ge=1, le=10_000)  # a planner rollout longer than this drops the task
    # a planner rollout running longer than this drops the task (BabyAIBot's drop-position search
    # was seen to loop for minutes on one task of 20,000, its memory growing)
    timeout_s: float = Field(60.0, gt=0)
    # the share of a split's tasks the planner may drop (gave up, too long, raised inside its own
    # code) before the build stops with the count and the first reasons: a broken planner must not
    # leave a silently thin memory
    max_dropped_share: float = Field(0.01, ge=0, le=1, json_schema_extra=JUDGES_ONLY)

    def identity(self) -> dict:
        """What shapes a planner episode's outcome (the drop limit only judges them)."""
        return identity_dump(self)


class ExplorerConfig(_Strict):
    """The reference-following explorer (the embedded default policy)."""

    epsilon: float = Field(0.05, ge=0, le=1)  # chance of a random action per step
    frontier_noise: float = Field(3.0, ge=0)  # random weight added to each frontier's cost (exploration spread)
    anchor_weight: float = Field(8.0, ge=0)  # cost per cell of distance from the reference's anchors
    scan_steps: int = Field(3, ge=0, le=3)  # turns to look around where a hint pointed
    follow_reference: bool = True  # false: ignore the reference (the plain explorer)


class EpisodeConfig(_Strict):
    """How long an episode may run."""

    horizon_per_subtask: int = Field(40, ge=1, le=10_000)  # the step limit H of one sub-task


class Ai2ThorConfig(ThorSettings):
    """The ai2thor backend: a task file and the Controller's settings (see mart_dist/envs/ai2thor/)."""

    tasks_file: Path  # the AI2-THOR task file (format: mart_dist/envs/ai2thor/tasks.py)

    def env_kwargs(self) -> dict:
        return self.model_dump(mode="json", exclude={"tasks_file"})


class FaultConfig(_Strict):
    """How simulator failures are contained; none of them is ever an agent's task failure."""

    step_timeout_s: float = Field(30.0, gt=0)  # one simulator call (a backend's start has its own timeout)
    episode_timeout_s: float = Field(600.0, gt=0)  # one whole episode
    max_attempts: int = Field(3, ge=1, le=100)  # per episode, the simulator restarted in between
    max_actor_deaths: int = Field(3, ge=1, le=100)  # per episode, before it is an infra_error
    # with no live actor left (every node lost), how long to wait for a replacement to be placed
    # before the job stops (exit 1, episodes kept; a rerun resumes)
    no_capacity_timeout_s: float = Field(600.0, gt=0)


class PoolSettings(_Strict):
    """How a job's rollout pool batches and writes its episodes (and the test-only fault injection)."""

    fault_injection: FaultInjection | None = None
    shard_episodes: int = Field(200, ge=1)  # rows per Parquet shard (also flushed every 30 s)
    max_in_flight_per_actor: int = Field(2, ge=1, le=64)  # actor calls queued per actor
    episodes_per_call: int = Field(8, ge=1, le=256)  # episodes in one actor call (fewer driver round trips)

    def pool_settings(self) -> dict:
        return {name: getattr(self, name) for name in PoolSettings.model_fields}


class BuildMemoryConfig(PoolSettings):
    """Job ``build-memory``: the benchmark's task tables and the planner's expert memory per split."""

    output_dir: Path  # tasks/, memory/, manifest.json
    env: Literal["babyai", "ai2thor"] = "babyai"  # the simulator backend
    benchmark: BenchmarkConfig = BenchmarkConfig()  # babyai: the generated benchmark
    ai2thor: Ai2ThorConfig | None = None  # ai2thor: the task file and controller settings
    planner: PlannerConfig = PlannerConfig()  # the expert planner's limits
    faults: FaultConfig = FaultConfig()  # simulator failures: retried, then the task's episode is an infra_error
    ray: RayConfig = RayConfig()
    store_images: bool = True  # keep every observation's PNG in the memory (the MLLM and the scorer read them)

    @model_validator(mode="after")
    def _backend_settings(self):
        if self.env == "ai2thor" and self.ai2thor is None:
            raise ValueError("env 'ai2thor' needs an 'ai2thor' section (tasks_file, controller settings)")
        return self


class MllmConfig(_Strict):
    """The agent's MLLM: an OpenAI-compatible chat endpoint (``backend: api``: api.openai.com, or a
    vLLM server's /v1), or a LLaVA-family checkpoint run in the actor (``backend: local``)."""

    backend: Literal["api", "local"] = "api"  # api: an OpenAI-compatible endpoint; local: an HF model in the actor
    model_path: Path | None = None  # backend local: an HF model directory (weights, processor with a chat template)
    device: str | None = None  # backend local: default cuda when Ray gave the actor a GPU, else cpu
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"  # auto: bfloat16 on GPU, float32 on CPU
    base_url: str = "https://api.openai.com/v1"  # the endpoint (a vLLM server's /v1 works)
    model: str = "gpt-4o-2024-05-13"  # the model name the endpoint serves
    api_key_env: str | None = "OPENAI_API_KEY"  # the variable holding the key; null for a keyless vLLM server
    timeout_s: float = Field(60.0, gt=0)  # per request
    max_retries: int = Field(5, ge=0, le=100)  # retries of 429, 5xx, timeouts and connection errors
    backoff_base_s: float = Field(1.0, ge=0)  # first backoff; doubles per retry, with full jitter
    backoff_max_s: float = Field(30.0, ge=0)  # longest backoff
    # job-wide, shared by every rollout actor (each attempt counts, retries included): stops runaway spending
    max_requests: int | None = Field(None, ge=1)
    requests_per_s: float | None = Field(None, gt=0)  # job-wide rate limit over every actor (the endpoint's quota)
    temperature: float = Field(0.0, ge=0, le=2)  # 0: greedy
    max_tokens: int = Field(512, ge=1)  # most tokens in one answer
    tokens_per_image: int = Field(255, ge=0)  # for the dry-run estimate (GPT-4o: 85 + 170 per 512-px tile)
    # most images in one request (a vLLM server's --limit-mm-per-prompt): beyond it, references and
    # trajectories to abstract send an evenly spaced subset of their images
    max_images: int = Field(16, ge=3)
    # OpenAI's image detail: low is a flat 85 tokens an image (GPT-4o), enough for BabyAI's small views
    image_detail: Literal["auto", "low", "high"] = "auto"
    # verifier: the environment tells the agent when a sub-task is done; mllm: the agent's own
    # judgement after each step decides (the paper's loop). Recorded success is the verifier's either way.
    success_detection: Literal["verifier", "mllm"] = "verifier"

    @model_validator(mode="after")
    def _local_needs_a_path(self):
        if self.backend == "local" and self.model_path is None:
            raise ValueError("mllm.backend 'local' needs mllm.model_path (a local LLaVA-family model directory)")
        return self


class AgentSettings(_Strict):
    """Who acts in the rollouts, and what the agent is handed of a reference."""

    explorer: ExplorerConfig = ExplorerConfig()
    policy: Literal["explorer", "mllm"] = "explorer"  # mllm: the paper's MLLM agent over the `mllm` endpoint
    mllm: MllmConfig = MllmConfig()
    # milestones: the deterministic abstraction; mllm: the paper's MLLM abstraction over the `mllm` endpoint
    abstraction: Literal["milestones", "mllm"] = "milestones"

    @model_validator(mode="after")
    def _judge_needs_the_mllm_agent(self):
        if self.mllm.success_detection == "mllm" and self.policy != "mllm":
            raise ValueError(f"mllm.success_detection 'mllm' steers the MLLM agent; policy is {self.policy!r} (set policy: mllm)")
        return self

    def uses_mllm(self) -> bool:
        return self.policy == "mllm" or self.abstraction == "mllm"

    def agent_settings(self) -> AgentSettings:
        """Just the agent's settings (a job config that extends them has more)."""
        return AgentSettings(**{name: getattr(self, name) for name in AgentSettings.model_fields})


class ReferenceEffectConfig(_Strict):
    """Job ``reference-effect``: explorer SR/steps with no, a same-scene and a misleading reference."""

    memory_dir: Path  # build-memory's output_dir
    output_dir: Path | None = None  # default: <memory_dir>/reference_effect/<split>
    split: Literal["train", "test"] = "test"  # whose tasks and memory
    repeats: int = Field(5, ge=1, le=1000)  # episodes per task and condition
    seed: int = 0  # the start seeds
    max_tasks: int | None = Field(None, ge=1)  # a quick subset
    episode: EpisodeConfig = EpisodeConfig()  # how long an episode may run
    explorer: ExplorerConfig = ExplorerConfig()
    ray: RayConfig = RayConfig()


class PlanConfig(_Strict):
    """The rollout plan: per train task, K references x R repeats, plus R no-reference episodes."""

    references_per_task: int = Field(8, ge=2, le=256)  # K
    repeats: int = Field(4, ge=1, le=1000)  # R
    # how the K references are chosen (mart_dist/rollout/plan.py)
    # stage1: the scene encoder's top-(K - random_references) over the memory plus random others
    # (the collection's scene_encoder); the task's own trajectory is a candidate for half of the tasks
    strategy: Literal["uniform", "stratified", "stratified_similar", "retrieval", "coverage", "stage1"] = "stratified"
    same_scene_fraction: float = Field(0.5, ge=0, le=1)  # stratified: share of same-scene references
    random_references: int = Field(2, ge=0, le=256)  # stage1: of the K, drawn uniformly from the rest of the memory
    seed: int = 0  # reference choice and start seeds
    max_tasks: int | None = Field(None, ge=1)  # a quick subset


class MlflowConfig(_Strict):
    """Tracking: one MLflow run per job (nested under the pipeline's run in a pipeline)."""

    enabled: bool = True  # false: no runs (curves and tables are still written to the output folders)
    # default: sqlite:///<output_dir>/../mlflow.db (a pipeline's: <output_dir>/mlflow.db, which its stages share)
    tracking_uri: str | None = None
    experiment: str = "mart-dist"  # the experiment the runs go to
    run_name: str | None = None  # default: <job>-<folder name>


class CollectConfig(AgentSettings, PoolSettings):
    """Job ``collect-preferences``: K-reference rollouts -> episodes, SR table, preference pairs."""

    memory_dir: Path  # build-memory's output_dir
    output_dir: Path  # episodes/, sr.parquet, pairs.parquet, plan.json, logs/
    split: Literal["train", "test"] = "train"  # the memory split whose tasks are rolled out
    plan: PlanConfig = PlanConfig()
    episode: EpisodeConfig = EpisodeConfig()  # how long an episode may run
    ray: RayConfig = RayConfig()
    faults: FaultConfig = FaultConfig()
    mlflow: MlflowConfig = MlflowConfig()
    # JSON {task_id: [reference ids]}: exactly these references instead of plan.strategy (a round of
    # the interactive loop rolls out the current scorer's top-k); no no-reference episodes
    references_file: Path | None = None
    store_images: bool = False  # keep every observation's PNG in the episode rows (o_1's is always kept)
    scene_encoder: Path | None = None  # plan.strategy stage1: the stage-1 encoder that picks the candidates
    # index-memory's index of this split (<memory_dir>/index/<split>): stage 1 scores only its
    # stage1_candidates best trajectories when the memory holds more; null: the whole memory
    memory_index: Path | None = None
    stage1_candidates: int = Field(256, ge=1)

    @model_validator(mode="after")
    def _stage1_plan_needs_encoder(self):
        if self.plan.strategy == "stage1" and self.scene_encoder is None and self.references_file is None:
            raise ValueError("plan.strategy 'stage1' needs scene_encoder (pretrain-scene-encoder's output)")
        return self


class LocalModelConfig(_Strict):
    """A tiny LLaVA built from configs in code (random init)."""

    hidden: int = Field(64, ge=8)  # language model width
    intermediate: int = Field(128, ge=8)  # MLP width
    layers: int = Field(2, ge=1)  # language model layers
    heads: int = Field(4, ge=1)  # attention heads
    max_positions: int = Field(2048, ge=64)  # longest sequence
    vision_hidden: int = Field(32, ge=8)  # vision tower width
    vision_layers: int = Field(1, ge=1)  # vision tower layers
    vision_heads: int = Field(2, ge=1)  # vision attention heads
    image_size: int = Field(32, ge=8)  # input image side in pixels
    patch_size: int = Field(8, ge=2)  # vision patch side in pixels
    seed: int = 0  # weight initialisation


class LoraSettings(_Strict):
    enabled: bool = True  # false: full fine-tuning
    r: int = Field(16, ge=1)  # LoRA rank
    alpha: int = Field(32, ge=1)  # LoRA scaling numerator
    dropout: float = Field(0.05, ge=0, lt=1)  # LoRA dropout
    # Only the language model's attention projections (a bare 'q_proj' would also hit CLIP).
    target_modules: str = r"language_model\..*\.(q_proj|k_proj|v_proj|o_proj)"


class FusionSettings(_Strict):
    """``backbone: text_fusion``: the trained fusion over the frozen towers (retrieval/fusion.py)."""

    dim: int = Field(128, ge=8)  # width of the fusion's tokens
    heads: int = Field(4, ge=1)  # cross-attention heads (dim must divide by it)
    layers: int = Field(1, ge=0, le=8)  # cross-attention blocks (0: the cosines and the pooled query only)
    # the head's output in stage 1's units (1/tau of the scene encoder's InfoNCE): comparable to the prior
    head_scale: float = Field(20.0, gt=0)
    tower: Literal["pretrained", "random"] = "pretrained"  # random: the text tower's architecture untrained (ablation)
    max_tokens: int = Field(128, ge=8, le=512)  # a segment's word pieces kept by the text tower
    seed: int = 0  # the random tower's initialisation

    @model_validator(mode="after")
    def _heads_divide(self):
        if self.dim % self.heads:
            raise ValueError(f"fusion.dim {self.dim} is not a multiple of fusion.heads {self.heads}")
        return self


class ScorerModelConfig(_Strict):
    """The retriever backbone. ``model_name_or_path: null`` builds the local tiny model (``llava``,
    ``llava_next``) or takes the shipped all-MiniLM-L6-v2 as the text tower (``text_fusion``)."""

    # LlavaForConditionalGeneration, LlavaNextForConditionalGeneration, or text_fusion: frozen
    # pretrained towers with a trained fusion (retrieval/fusion.py)
    backbone: Literal["llava", "llava_next", "text_fusion"] = "llava"
    model_name_or_path: str | None = None  # e.g. llava-hf/llava-v1.6-mistral-7b-hf or a local dir
    fusion: FusionSettings = FusionSettings()  # backbone text_fusion only
    local: LocalModelConfig = LocalModelConfig()
    template: str = "compact"  # a built-in name (compact | paper) or a path to a template file
    max_milestone_images: int = Field(2, ge=0, le=64)  # milestone images in one prompt (after o_1)
    use_images: bool = True  # false: text-only prompts
    # what the prompt images pass through: the backbone's own vision tower (CLIP on the 7B path; the
    # local model's is a random ViT), or scene_encoder: stage 1's frozen encoder, one token per view
    # through a trained projector (retrieval/eye.py; needs the training's scene_encoder)
    eye: Literal["vision_tower", "scene_encoder"] = "vision_tower"
    # also score a "no reference" item, trained on the no-reference episodes' SR (abstention):
    # MART+Abstain hands the agent no reference when that item outscores every candidate
    no_reference_item: bool = True
    # add stage 1's logit to the score: q = w . h_last + b + a * s1(o_1, reference) / tau, a learned
    # (from 1: training starts at stage 1's order), s1 the scene encoder's late interaction and tau
    # its InfoNCE temperature; the scorer then learns what stage 1 misses. Needs the training's
    # scene_encoder; the saved scorer records it and scores with it wherever it runs
    stage1_prior: bool = False
    # a pretrained scorer to start from (pretrain-retriever's output_dir/pretrain_retriever/scorer, full
    # fine-tuning): its backbone weights and score head, and its base model (the same tokenizer)
    init_from: Path | None = None
    # a LoRA scorer of an earlier round to continue from (its adapter, score head and base model)
    warm_start: Path | None = None
    max_length: int = Field(1024, ge=16)  # longest prompt in tokens (a longer one is an input error)
    lora: LoraSettings = LoraSettings()  # the adapter on the language model's attention
    train_projector: bool = False  # also train the vision-language projector in full
    dtype: Literal["float32", "bfloat16"] = "float32"  # bfloat16 on GPUs
    gradient_checkpointing: bool = False  # trade compute for memory (large models)

    @model_validator(mode="after")
    def _fusion_parts(self):
        if self.backbone != "text_fusion":
            return self
        if self.lora.enabled:
            raise ValueError("backbone text_fusion: its towers are frozen and its fusion trains in full; set lora.enabled: false")
        if self.template in ("compact", "fused", "paper"):
            raise ValueError(f"backbone text_fusion reads the 'fusion' template's segments, not template '{self.template}'")
        if self.train_projector or self.gradient_checkpointing:
            raise ValueError("backbone text_fusion: train_projector and gradient_checkpointing are LLaVA's settings")
        return self


class OptimConfig(_Strict):
    epochs: int = Field(8, ge=1, le=10_000)  # passes over the training tasks
    lr: float = Field(5e-4, gt=0)  # peak learning rate
    projector_lr: float | None = Field(None, gt=0)  # the projector's (default: lr)
    weight_decay: float = Field(0.0, ge=0)  # AdamW weight decay
    warmup_ratio: float = Field(0.05, ge=0, lt=1)  # share of the steps spent warming up
    scheduler: Literal["cosine", "linear", "constant"] = "cosine"  # learning-rate schedule after warm-up
    tasks_per_batch: int = Field(4, ge=1)  # per worker and step
    # listwise: each reference of a task scored once; pairwise: per pair (the same loss)
    loss: Literal["listwise", "pairwise"] = "listwise"
    center_rewards_coefficient: float = Field(0.0, ge=0)  # penalty on the squared mean score
    margin_scale: float = Field(0.0, ge=0)  # margin = scale * (SR_w - SR_l)
    max_grad_norm: float = Field(1.0, gt=0)  # gradient clipping
    max_train_tasks: int | None = Field(None, ge=1)  # a quick subset
    val_fraction: float = Field(0.2, gt=0, lt=1)  # of scenes, held out
    decisive_margin: float = Field(0.5, gt=0, le=1)  # SR difference that makes a validation pair decisive
    seed: int = 0  # data order and initialisation
    # model.stage1_prior: before training, set the prior's weight a to the value that fits the
    # training pairs best with the rest of the score as it is (stage 1's 1/tau logit is over-confident)
    calibrate_prior: bool = False
    # model.stage1_prior: train only on the pairs within each task's top-k by stage 1 (what a
    # re-ranker of stage 1's top-k sees, evaluate.rerank_k); null: every pair
    pairs_within_stage1_top: int | None = Field(None, ge=2)
    # the scorer kept: the last epoch's, or the epoch (0 = untrained) best on this validation metric
    # (val_pick_sr: the measured SR of the pick among each validation task's rolled-out candidates,
    # both protocols, every task counts; top1 ones rank the whole validation memory as retrieval
    # does and count only tasks whose top-1 was rolled out; ties keep the earlier epoch)
    select: Literal[
        "last",
        "val_pick_sr",
        "val_novel_task_pick_sr",
        "val_novel_task_top1_probed_sr",
        "val_novel_task_top1_saw_target",
        "val_novel_task_top1_same_scene",
        "val_decisive_acc",
    ] = "last"


class DistributedConfig(_Strict):
    num_workers: int = Field(2, ge=1)  # Ray Train workers
    use_gpu: bool = False  # one GPU per worker (nccl); else gloo on CPU
    cpus_per_worker: float = Field(1.0, gt=0)  # CPUs Ray reserves per worker
    strategy: Literal["ddp", "deepspeed"] = "ddp"  # ddp, or DeepSpeed ZeRO (zero_stage)
    zero_stage: int = Field(2, ge=0, le=2)  # ZeRO-3 would need parameter gathering for rank-0 validation and checkpoints
    # restarts of the worker group after a worker or node failure, each from the latest checkpoint
    # (Ray Train's FailureConfig; -1: unlimited). A non-finite loss or bad data is never retried.
    max_failures: int = Field(3, ge=-1, le=1000)
    # fewer training tasks than this (ddp on CPU): every rank runs in the driver's process, one after
    # the other, equal to the worker group's run (train/loop.py): a worker group's start-up (about
    # 20-40 s) outweighs a few hundred small steps
    in_process_below: int = Field(64, ge=0)


class TrainRetrieverConfig(_Strict):
    """Job ``train-retriever``: Bradley-Terry fine-tuning of the MLLM scorer with Ray Train."""

    memory_dir: Path  # build-memory's output_dir
    collect_dir: Path  # collect-preferences' output_dir
    output_dir: Path  # scorer/, ray_train/, learning_curve.png, summary.json
    model: ScorerModelConfig = ScorerModelConfig()  # the scorer
    optim: OptimConfig = OptimConfig()  # the optimiser and the data split
    distributed: DistributedConfig = DistributedConfig()  # Ray Train workers and strategy
    ray: RayConfig = RayConfig()
    mlflow: MlflowConfig = MlflowConfig()  # tracking
    similarity_baseline: bool = True  # also score validation with MiniLM text cosine
    # collection: the measured SR pairs of collect_dir; generated: labels from the generator's facts
    # on memory_dir's train split (same scene and saw a target), for pretraining only
    data: Literal["collection", "generated"] = "collection"
    # further collections (rounds of the interactive loop): their episodes join collect_dir's, and
    # SR and pairs are computed over the union (episode ids are shared, so none counts twice)
    extra_collect_dirs: list[Path] = []
    generated_references: int = Field(8, ge=2, le=256)  # data generated: candidates per task
    checkpoint_storage: str | None = None  # Ray Train storage_path (a dir or s3:// / gs:// URI); default <output_dir>/ray_train
    scene_encoder: Path | None = None  # model.stage1_prior: pretrain-scene-encoder's output

    @model_validator(mode="after")
    def _prior_inputs(self):
        if self.model.eye == "scene_encoder" and (self.scene_encoder is None or not self.model.use_images):
            raise ValueError("model.eye scene_encoder sees the prompt images with stage 1: set scene_encoder, model.use_images")
        if self.model.stage1_prior and self.scene_encoder is None:
            raise ValueError("model.stage1_prior needs scene_encoder (pretrain-scene-encoder's output)")
        if self.optim.pairs_within_stage1_top is not None and not self.model.stage1_prior:
            raise ValueError("optim.pairs_within_stage1_top ranks by stage 1's logit: set model.stage1_prior: true")
        if self.model.stage1_prior and self.model.no_reference_item:
            raise ValueError("model.stage1_prior: a 'no reference' item has no stage-1 score; set model.no_reference_item: false")
        return self


class PretrainConfig(_Strict):
    """Job ``pretrain-retriever``: the local scorer's pretraining on generated scenes (disjoint from
    the benchmark's: another seed). ``labels: interaction`` (the paper's loop on generated homes):
    the collection's agent rolls out stage 1's candidates for every generated task and the SRs it
    measures are the Bradley-Terry labels; ``labels: generated``: the generator's facts (same home
    and saw a target) label the candidates. It plays the role LLaVA's own pretraining plays in the
    paper; BT fine-tuning then starts from it (``model.init_from``)."""

    output_dir: Path  # pretrain_memory/ (labels generated) and pretrain_retriever/ go here
    labels: Literal["generated", "interaction"] = "generated"
    # labels interaction: collect-preferences' fields minus its paths (plan, explorer, episode, ...):
    # the same agent and repeats as the benchmark's collection (the pipeline fills it from its collect section)
    collect: dict = Field(default_factory=dict)
    # labels interaction: a config's rollouts are kept in <cache_dir>/<hash of benchmark, planner,
    # collect and the encoder>/ and reused (default: <output_dir>/interaction)
    cache_dir: Path | None = None
    # shared durable storage for the cache (s3://bucket/prefix, gs://..., file:///...): an entry missing
    # in cache_dir is fetched from there, one built here is uploaded there (marker last); null: local only
    cache_uri: str | None = None
    scene_encoder: Path | None = None  # labels interaction: stage 1 (the candidates; model.stage1_prior)
    benchmark: BenchmarkConfig = BenchmarkConfig(
        seed=1_000_003, train_scenes=400, test_scenes=1
    )  # the generated scenes (another seed than the benchmark's)
    planner: PlannerConfig = PlannerConfig()  # the expert planner's limits
    references_per_task: int = Field(8, ge=2, le=256)  # candidates per task
    model: ScorerModelConfig = ScorerModelConfig(
        lora=LoraSettings(enabled=False), no_reference_item=False
    )  # the local scorer, fully trained
    optim: OptimConfig = OptimConfig(epochs=4, lr=1e-3, val_fraction=0.05)  # the optimiser
    distributed: DistributedConfig = DistributedConfig()  # Ray Train workers
    ray: RayConfig = RayConfig()
    mlflow: MlflowConfig = MlflowConfig()  # tracking

    @model_validator(mode="after")
    def _full_fine_tuning(self):
        if self.labels == "interaction":
            if self.scene_encoder is None:
                raise ValueError("labels interaction: the candidates are stage 1's, set scene_encoder")
            self.interaction_collect(Path("."), None)  # its collect section is valid before anything runs
        elif self.collect:
            raise ValueError(f"collect: {sorted(self.collect)} only apply with labels: interaction")
        if self.model.stage1_prior and self.scene_encoder is None:
            raise ValueError("model.stage1_prior needs scene_encoder (pretrain-scene-encoder's output)")
        if self.model.lora.enabled:
            raise ValueError("pretraining trains the whole local model: set model.lora.enabled: false")
        if self.model.model_name_or_path:
            raise ValueError("pretraining is for the local tiny model: model.model_name_or_path must be null")
        return self

    def interaction_collect(self, data_dir: Path, memory_index: Path | None) -> CollectConfig:
        """labels interaction: the collection on the generated memory in ``data_dir``."""
        paths = {"memory_dir": data_dir, "output_dir": data_dir / "collect", "scene_encoder": self.scene_encoder}
        clash = sorted(set(self.collect) & {*paths, "memory_index"})
        if clash:
            raise ValueError(f"collect: {clash} are set by the pretraining (its memory, index and encoder)")
        try:
            return CollectConfig.model_validate(
                {**paths, "memory_index": memory_index, "ray": self.ray, "mlflow": self.mlflow, **self.collect}
            )
        except ValidationError as e:
            raise ValueError(f"collect: invalid\n{_describe(e)}") from None


class SceneEncoderConfig(_Strict):
    """Job ``pretrain-scene-encoder``: stage 1 of retrieval, a small image encoder trained
    contrastively on a stream of generated homes (other seeds than any benchmark's, so disjoint
    from every split). Its identity is this config minus the paths, Ray and MLflow settings: the
    trained encoder lands in ``<cache_dir>/<config hash>/`` and is reused by every run with the
    same config."""

    cache_dir: Path = Path("runs/scene_encoders")  # trained encoders, one folder per config hash
    # a copy of the trained encoder goes here too (e.g. runs/local/scene_encoder, the path that
    # collect-preferences and evaluate take as scene_encoder); null: only the cache
    export_dir: Path | None = None
    seed: int = 0  # the stream's homes, the initialisation and the batch order
    # one chunk of the stream: its homes' layout and rendering (the chunk's seed replaces seed);
    # the rendering must match the benchmark's (room_colours, tile_size, first_observation)
    benchmark: BenchmarkConfig = BenchmarkConfig(train_scenes=32, test_scenes=1)
    planner: PlannerConfig = PlannerConfig()  # the expert planner's limits
    window_chunks: int = Field(12, ge=1, le=1000)  # recent chunks a batch is drawn from (older ones are dropped)
    # a new chunk of homes enters the window every this many steps (the trainer waits for it if the
    # planner is behind): the schedule, and so the encoder, does not depend on the machine's speed
    steps_per_chunk: int = Field(15, ge=1, le=100_000)
    steps: int = Field(300, ge=1, le=1_000_000)  # optimiser steps
    batch_scenes: int = Field(48, ge=2, le=1024)  # homes per batch (one query and one positive each)
    hard_negatives: int = Field(16, ge=0, le=1024)  # extra references of other homes with a query's instruction
    # ANCE-style: hard negatives from the encoder's own ranking of the window, refreshed every
    # mine_every steps; this many kept per query (0: the hard negatives share its instruction)
    mined_negatives: int = Field(0, ge=0, le=1024)
    mine_every: int = Field(50, ge=1, le=100_000)
    # the mined negatives' pool: every home of the last this many chunks of the stream, not only
    # the window's (0: the window); mining at the scale a large memory has
    mine_bank_chunks: int = Field(0, ge=0, le=100_000)
    # a batch's positive: room (a sibling that shows o_1's room, where the home has one) | home (any sibling)
    positives: Literal["room", "home"] = "room"
    lr: float = Field(1e-3, gt=0)  # peak learning rate (one-cycle)
    tau: float = Field(0.05, gt=0)  # InfoNCE temperature
    # the images of a reference stage 1 sees: first | milestones2 | milestones (the start and every
    # milestone) | all (every step: measured best, 0.74 against 0.58 for milestones with one encoder)
    images: Literal["first", "milestones2", "milestones", "all"] = "all"
    train_views: int = Field(16, ge=0, le=4096)  # views per reference in a training batch, drawn at random (0: all)
    dim: int = Field(64, ge=4, le=4096)  # embedding size per view
    channels: list[int] = Field(default_factory=lambda: [32, 64, 128], min_length=3, max_length=3)  # conv widths
    # local descriptors: each view pooled over a regions x regions grid, regions^2 vectors a view (1: one a view)
    regions: int = Field(1, ge=1, le=7)
    eval_every: int = Field(100, ge=1)  # steps between the curves' points
    eval_scenes: int = Field(40, ge=2, le=10_000)  # held-out generated homes for the curves
    # a benchmark memory (build-memory's output_dir) whose train split is also scored at every
    # curve point: a curve only, never training data, not part of the identity
    eval_memory_dir: Path | None = None
    # curves with this many distractor trajectories (expert trajectories of generated homes of
    # their own, the same for every encoder, built once into <cache_dir>/distractors/) beside the
    # benchmark memory (the held-out homes without eval_memory_dir); a curve only, not the identity
    eval_distractors: list[int] = Field(default_factory=list, max_length=4)
    # ... and these sizes at the last curve point only (20,000 take minutes of embedding a point)
    final_distractors: list[int] = Field(default_factory=list, max_length=4)
    # shared durable storage for the cache (s3://bucket/prefix, gs://..., file:///...): an encoder
    # missing in cache_dir is fetched from there, one trained here is uploaded there; null: local only
    cache_uri: str | None = None
    ray: RayConfig = RayConfig()
    mlflow: MlflowConfig = MlflowConfig()

    def identity(self) -> dict:
        # the planner's time limit is not part of it: it drops no task that finishes
        exclude = {
            "cache_dir": True,
            "cache_uri": True,
            "export_dir": True,
            "eval_memory_dir": True,
            "eval_distractors": True,
            "final_distractors": True,
        }
        planner_limits = {"timeout_s", "max_dropped_share"}
        out = self.model_dump(mode="json", exclude={**exclude, "ray": True, "mlflow": True, "planner": planner_limits})
        # levers added after encoders were shipped: at their defaults they leave an encoder's name as it was
        for key in ("mined_negatives", "mine_every", "mine_bank_chunks", "positives", "regions"):
            if out[key] == type(self).model_fields[key].default:
                del out[key]
        return out

    @property
    def run_root(self) -> Path:
        """Where its MLflow store and log go: beside ``export_dir`` (a run folder), else the cache."""
        return Path(self.export_dir).parent if self.export_dir else Path(self.cache_dir)


class IndexConfig(_Strict):
    """Stage 1's memory index (:mod:`mart_dist.retrieval.stage1.index`): a few k-means centroids of each
    trajectory's views, scanned exactly below ``exact_below`` trajectories, in FAISS above."""

    per_trajectory: int = Field(4, ge=1, le=64)  # centroids kept per trajectory
    exact_below: int = Field(50_000, ge=0)  # trajectories: below this, exact search
    # FAISS index factory ({nlist}: about 4 sqrt(vectors)); 16-byte product codes, 98 B/trajectory with the
    # ids; np: no polysemous training (its Hamming order is unused here, and it was 80% of the build)
    factory: str = "IVF{nlist},PQ16np"
    nprobe: int = Field(32, ge=1)  # inverted lists a query visits
    fanout: int = Field(1024, ge=1)  # centroids each query vector asks FAISS for
    # FAISS mode: the first pass asks with this many k-means centroids of the query's vectors
    # (weighted by their clusters' sizes), the second pass with all of them; 0: every vector
    query_vectors: int = Field(6, ge=0)
    # FAISS mode: this many best trajectories by the first pass are scored again on their own
    # centroids, decoded from rescore_codes (a FAISS factory string: SQ4 is 32 B a centroid); 0: no second pass
    rescore: int = Field(2048, ge=0)
    rescore_codes: str = "SQ4"


class IndexMemoryConfig(_Strict):
    """Job ``index-memory``: stage 1's index of a memory, embedded with Ray Data (``map_batches``
    in tasks that load the scene encoder once per worker process) and written beside the memory
    (``<memory_dir>/index/<split>/``). Rerun on a memory that changed, it embeds only the new
    trajectories and drops the deleted ones; a new encoder rebuilds it."""

    memory_dir: Path  # build-memory's output_dir
    scene_encoder: Path  # pretrain-scene-encoder's output
    splits: list[Literal["train", "test"]] = Field(default_factory=lambda: ["train", "test"], min_length=1)
    images: Literal["first", "milestones2", "milestones", "all"] | None = None  # default: the encoder's own
    index: IndexConfig = IndexConfig()
    workers: int = Field(2, ge=1, le=10_000)  # Ray Data tasks that embed at once
    worker_num_cpus: float = Field(1.0, gt=0)  # CPUs per task; torch runs that many threads (at least 1)
    batch_size: int = Field(16, ge=1, le=100_000)  # trajectories per map_batches call
    # fewer new trajectories than this are embedded in the driver's process, batch by batch with the
    # same function: a Ray Data pipeline's start-up (about 10 s) outweighs embedding a few hundred
    in_process_below: int = Field(1000, ge=0)
    ray: RayConfig = RayConfig()


class Experiment(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")  # its folder name
    overrides: dict = {}  # nested fields to change in the base config


class SweepConfig(_Strict):
    """Job ``sweep-retriever``: one base train-retriever config, a list of named overrides."""

    base: Path  # a train-retriever config file
    output_dir: Path  # one training per experiment under <output_dir>/<name>, and sweep.md
    experiments: list[Experiment] = Field(min_length=1)  # named override sets


METHODS = NAMES  # mart_dist.methods describes each
# with_own: the paper's protocol, the test memory holds each test task's own expert trajectory;
# novel_task: it does not (the scene's other tasks and other scenes' tasks remain)
PROTOCOLS = ("with_own", "novel_task")
STAGE1_METHODS = ("Scene encoder", "Scene encoder + RAP", "MART", "MART+Abstain", "MART w/o Abstraction")


class RapConfig(_Strict):
    """RAP's per-modality similarity: text_weight * text cosine + image_weight * image cosine."""

    text_weight: float = Field(0.5, ge=0)  # weight of the MiniLM text cosine
    image_weight: float = Field(0.5, ge=0)  # weight of the image cosine
    image_encoder: Literal["colour_histogram", "clip"] = "colour_histogram"  # colour_histogram (local) or clip
    clip_model: str | None = None  # hub id or dir of a CLIP vision tower, for image_encoder: clip

    @model_validator(mode="after")
    def _clip_needs_weights(self):
        if self.image_encoder == "clip" and not self.clip_model:
            raise ValueError("image_encoder 'clip' needs clip_model (e.g. openai/clip-vit-large-patch14-336)")
        return self


class RetrievalActorsConfig(_Strict):
    """The evaluation's retrieval on Ray actors: each loads the retrievers once and ranks a share
    of the tasks (all repeats of a task on one actor, which reuses the task's rendered references)."""

    num_actors: int = Field(2, ge=1, le=1024)  # retrieval actors (fewer when there are fewer tasks)
    num_cpus: float = Field(1.0, gt=0)  # CPUs Ray reserves per actor; torch runs that many threads (at least 1)


class EvaluateConfig(AgentSettings):
    """Job ``evaluate``: every method on the unseen (test) tasks, R repeats, on the rollout actors.

    A probe (K references x a few repeats per test task, like the collection) measures the SR of
    (task, reference) pairs: it gives the Oracle, figure 2's data and o_1 of every task.
    """

    memory_dir: Path  # build-memory's output_dir
    scorer_dir: Path  # a trained scorer: train-retriever's output_dir/scorer, or models:/<name>/<version> (the registry)
    output_dir: Path  # probe/, retrievals.parquet, rollouts/, results.*, plots
    split: Literal["train", "test"] = "test"  # the unseen tasks and their memory
    # see mart_dist/methods.py; default: every method (those of stage 1 only with a scene_encoder)
    methods: list[str] = Field(default_factory=lambda: list(METHODS), min_length=1)
    repeats: int = Field(5, ge=1, le=1000)  # R: episodes per task and method, each from its own start
    seed: int = 0  # the evaluation's start seeds
    max_tasks: int | None = Field(None, ge=1)  # a quick subset
    top_k: int = Field(8, ge=1)  # SL and Sim+FTM: candidates kept by similarity
    # stage 1 (pretrain-scene-encoder's output): the Scene encoder method, and the candidates of
    # two-stage MART and MART+Abstain; null: those methods cannot run
    scene_encoder: Path | None = None
    stage1_images: Literal["first", "milestones2", "milestones", "all"] | None = None  # default: the encoder's own
    rerank_k: int = Field(8, ge=1)  # MART: stage 1's top-k the scorer re-ranks (a training candidate set's size)
    # index-memory's index of this split (<memory_dir>/index/<split>): stage 1 scores only its
    # stage1_candidates best trajectories when the memory holds more; null: the whole memory
    memory_index: Path | None = None
    stage1_candidates: int = Field(256, ge=1)
    # the head of each method's ranking that is kept (retrievals.parquet): a memory of 10^4 would
    # otherwise store 10^4 rows per query and method
    keep_ranks: int = Field(256, ge=8)
    # MART+Abstain: its threshold on stage 1's top-1 score is calibrated on this collection (the
    # train tasks' SR with stage 1's top-1 against no reference); null: the scorer's own
    # "no reference" item decides
    abstain_calibration_dir: Path | None = None
    rap: RapConfig = RapConfig()
    # with_own: the paper's memory; novel_task: without the task's own trajectory
    protocols: list[Literal["with_own", "novel_task"]] = Field(default_factory=lambda: list(PROTOCOLS), min_length=1)
    # coverage: every same-scene trajectory (the own one included), the other scenes' trajectories with
    # the task's instruction, random others: the candidates either protocol's Oracle must see
    probe: PlanConfig = PlanConfig(references_per_task=8, repeats=2, strategy="coverage", seed=1)
    batch_size: int = Field(32, ge=1)  # candidates per forward pass
    prefix_cache: bool = True  # score candidates on the shared prefix's KV cache (same scores, faster)
    retrieval: RetrievalActorsConfig = RetrievalActorsConfig()  # the Ray actors that rank the queries
    episode: EpisodeConfig = EpisodeConfig()  # how long an episode may run
    ray: RayConfig = RayConfig()
    faults: FaultConfig = FaultConfig()
    mlflow: MlflowConfig = MlflowConfig()  # tracking

    @field_validator("methods")
    @classmethod
    def _known_methods(cls, v: list[str]) -> list[str]:
        unknown = [m for m in v if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}; known: {list(METHODS)}")
        return list(dict.fromkeys(v))

    @model_validator(mode="before")
    @classmethod
    def _default_methods(cls, data):
        if isinstance(data, dict) and data.get("methods") is None:
            with_stage1 = data.get("scene_encoder") is not None
            data = {**data, "methods": [m for m in METHODS if with_stage1 or m not in STAGE1_METHODS]}
        return data

    @model_validator(mode="after")
    def _stage1_needs_encoder(self):
        staged = [m for m in self.methods if m in STAGE1_METHODS]
        if staged and self.scene_encoder is None:
            raise ValueError(f"methods {staged} rank with stage 1: set scene_encoder (pretrain-scene-encoder's output)")
        return self


C = TypeVar("C", bound=BaseModel)


def load_config(path: str | Path, cls: type[C], overrides: list[str] | tuple[str, ...] = ()) -> C:
    """Read ``path`` (YAML) into ``cls``, after the dotted ``key=value`` ``overrides`` (values read
    as YAML: ``plan.repeats=2``, ``ray.address=null``); every failure is a :class:`ConfigError`
    naming the file, the field and the value."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(raw).__name__}")
    where = f"{path} with {' '.join(overrides)}" if overrides else str(path)
    for item in overrides:
        apply_override(raw, item, where)
    try:
        return cls.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(f"{where}: invalid config\n{_describe(e)}") from None


def apply_override(raw: dict, item: str, where: str) -> None:
    """Set ``raw[a][b][c] = value`` for ``a.b.c=value`` (sections are created as needed)."""
    key, sep, text = item.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise ConfigError(f"{where}: override {item!r} is not key=value (e.g. plan.repeats=2)")
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{where}: override {item!r}: the value is not valid YAML ({e})") from None
    node = raw
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise ConfigError(f"{where}: override {item!r}: '{'.'.join(parts[: i + 1])}' is a value, not a section")
        node = child
    node[parts[-1]] = value


def _describe(err: ValidationError) -> str:
    lines = []
    for item in err.errors():
        if not item["loc"]:  # a whole-config check: its message names the field and value itself
            lines.append(f"  {item['msg'].removeprefix('Value error, ')}")
            continue
        field = ".".join(str(p) for p in item["loc"])
        value = item.get("input")
        shown = "<missing>" if item["type"] == "missing" else repr(value)
        lines.append(f"  field '{field}': {item['msg']} (value: {shown})")
    return "\n".join(lines)
