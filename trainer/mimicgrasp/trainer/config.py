"""Training configuration: frozen dataclasses whose field docs are the ``--help``, and the
presets (a dict of configs, never if/elif chains)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from mimicgrasp.core.objects import SHAPES
from mimicgrasp.core.policy import PHYSICS_KEYS, OnnxPolicy
from mimicgrasp.core.wrist import PINCH_BELOW_SCALE


@dataclass(frozen=True)
class TaskConfig:
    """Which objects and hands episodes are drawn from."""

    shapes: tuple[str, ...] = ("sphere",)
    """Object shapes, drawn uniformly."""
    scale_range: tuple[float, float] = (0.5, 1.0)
    """lambda ~ U[lo, hi] (the paper trained on [0.5, 1.0])."""
    scale_step: float = 0.01
    """lambda is rounded to this grid so that compiled scenes are reused."""
    hand_randomisation: float = 0.0
    """Probability that an episode's hand gets random per-finger length scales."""
    finger_scale_range: tuple[float, float] = (0.7, 1.3)
    """Per-finger scale range of randomised hands."""
    uniform_hand_share: float = 0.0
    """Share of the randomised hands whose fingers all get one scale from finger_scale_range:
    a smaller or larger hand, as section 5.3's 0.7x and 1.3x hands are. The rest get one scale
    per finger."""
    offset_jitter_m: float = 0.0
    """Uniform +/- jitter of the object's position on the table."""
    sized_share: float = 0.0
    """Share of episodes whose object is a sized primitive (objects.SIZED_SHAPES, drawn
    uniformly) instead of the paper's form: each extent log-uniform in sized_extent_range,
    resting upright or lying (lying_share) at a uniform yaw (vecenv.sample_sized)."""
    sized_extent_range: tuple[float, float] = (0.02, 0.17)
    """m: the range of each full extent (edge, diameter, height) of sized primitives."""
    lying_share: float = 0.5
    """Share of sized primitives laid on their side (their z axis horizontal)."""
    procedural_share: float = 0.0
    """Share of episodes whose object is procedural (shapes.py: a random convex hull, a
    superquadric or a compound of two to four primitives), its longest extent within
    sized_extent_range, simulated as its hulls (the mesh form of the object model)."""
    approach_share: float = 0.0
    """Share of episodes whose wrist approach the planner draws (approach.plan, "auto":
    from above and from the side), uniformly among its approach_candidates best; the others
    come from above as the paper's."""
    approach_candidates: int = 4
    """How many of the planner's best approaches an episode draws among."""
    pinch_setting: str = ""
    """Reward setting of the episodes whose object the wrist pinches (lambda below
    wrist.PINCH_BELOW_SCALE); empty: the run's setting."""
    large_setting: str = ""
    """Reward setting of the episodes with lambda above large_from; empty: the run's setting."""
    large_from: float = 1.075
    """lambda above which large_setting applies (the size-band teacher's band edge)."""


def episode_setting(task: TaskConfig, setting: str, scale: float) -> str:
    """The reward setting of one episode of ``task`` with size factor ``scale``: the run's
    ``setting`` unless the task names another for pinched or large objects."""
    if task.pinch_setting and scale < PINCH_BELOW_SCALE:
        return task.pinch_setting
    if task.large_setting and scale > task.large_from:
        return task.large_setting
    return setting


def settings_name(names: Iterable[str]) -> str:
    """One name for several reward settings: each once, sorted, '+'-joined. A name that is
    already such a join (a run's, or a composition's) counts as its parts."""
    return "+".join(sorted({part for name in names for part in name.split("+") if part}))


def run_settings(task: TaskConfig, setting: str) -> str:
    """Every reward setting a run's episodes use (one name when the task names no other)."""
    return settings_name((setting, task.pinch_setting, task.large_setting))


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (Schulman et al. 2017)."""

    learning_rate: float = 1e-4
    """Adam step size, annealed linearly to 0."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip: float = 0.2
    """Surrogate clipping epsilon."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    epochs: int = 5
    """Optimisation epochs per update (a distillation's passes over its memory)."""
    minibatches: int = 4
    """Minibatches per epoch."""
    max_grad_norm: float = 0.5
    """Gradient clipping norm."""
    init_log_std: float = -1.2
    """Initial log standard deviation of the action distribution (normalised units)."""
    target_kl: float = 0.02
    """Stop an update's epochs early past this approximate KL."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this for learning (returns of about 10, not 100)."""
    fixed_std: float = 0.0
    """When above 0: the action distribution's standard deviation (normalised units), fixed
    for the whole stage instead of learned from init_log_std (and set over the one a stage
    started from an earlier one carries)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    name: str = "ours"
    """Run name: the folder under ``out_dir`` and the exported policy's name."""
    setting: str = "ours"
    """Reward setting: imitation, adaptation, deepmimic, ours (the paper's four), ours-hold
    (ours plus the hold term), ours-grip (plus the hold and penetration terms), ours-track
    (ours-grip with half the adaptive weight) or pinch (imitation with the hold and
    penetration terms, for pinched objects; reward.SETTINGS)."""
    task: TaskConfig = field(default_factory=TaskConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    num_envs: int = 32
    """Parallel environments; each update collects one full episode from each."""
    num_workers: int = 2
    """Threads stepping the environments, a shard each (0 or 1: the trainer's own thread)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes: with input and output, the paper's 4-layer network."""
    obs_layout: str = "paper"
    """Observation layout (observation.LAYOUTS): paper, the 199 values of eq. 1, or general,
    those and the object's extents and axes, world up, the approach axis and the
    palm-to-surface vector (docs/DESIGN.md "Observation")."""
    residual: bool = True
    """Actions are corrections to the reference's velocity at the current phase (the
    feed-forward lives inside the exported graph), instead of raw velocities."""
    total_steps: int = 3_000_000
    """Environment (control) steps to train for."""
    max_minutes: float = 0.0
    """Stop after this wall time (0: no limit)."""
    seed: int = 0
    """Seed of every random draw: same seed, same run."""
    out_dir: str = "runs"
    """Where runs write logs and checkpoints."""
    checkpoint_every: int = 20
    """Updates between checkpoints."""
    resume: str = ""
    """Checkpoint to resume from."""
    init_from: str = ""
    """The earlier stage of a curriculum, whose network (weights and observation normaliser)
    this run starts from: a preset's name (its run's ``<out_dir>/<preset>/checkpoint.pt``) or a
    checkpoint's path. The optimiser, step count and log start afresh."""
    teacher: str = ""
    """A policy (a teacher's name, of teacher_path, or an ONNX file of either observation
    layout) that this stage imitates by DAgger
    (Ross et al. 2011) instead of learning by PPO: the student acts, the teacher labels every
    state it visits, and the actor regresses the teacher's actions over the last
    teacher_buffer updates while the critic fits the episodes' returns. A warm start for the
    PPO stage that starts from it (init_from); docs/TRAINING.md "Distillation"."""
    teacher_mix: float = 0.5
    """Probability that the teacher's action is the one executed, at the first update of a
    distillation stage; it falls linearly to 0 at the last."""
    teacher_buffer: int = 8
    """Updates of labelled states the distillation regresses on (DAgger's aggregate, bounded)."""
    self_imitation: bool = False
    """Instead of PPO, the actor's mean regresses the actions its own noisy episodes took
    where they succeeded (held through the lift, penetration within
    core.rollout.CLEAN_PENETRATION_MM; filtered behaviour cloning over the last teacher_buffer
    updates), the critic their returns; the noise is ppo.fixed_std (or the learned std).
    With a teacher, the teacher's labels of every state are regressed as well (DAgger), the
    successful episodes' own actions beside them."""
    own_on_meshes: bool = False
    """With a teacher: the states of episodes on a mesh (the general task's procedural
    objects, which the teacher never saw) are labelled with the student's own executed
    actions where the episode held within core.rollout.CLEAN_PENETRATION_MM, and not at all where
    it did not; every other state keeps the teacher's label."""
    own_beyond_scales: tuple[float, float] = (0.0, 0.0)
    """With own_on_meshes: the episodes of hands with a segment scale outside this range (the
    scales the teacher was trained on) are labelled as the mesh episodes are; (0, 0): none."""
    imitation_critic: bool = True
    """An imitation stage (a teacher's, or self_imitation) also fits the critic to its
    episodes' returns: the warm start of a PPO stage that starts from it. Off, where no such
    stage follows: the actor learns the same, bit for bit, at half the learning's cost (the
    critic is as large as the actor; docs/TRAINING.md "Distillation")."""
    critic_warmup: int = 0
    """PPO updates at the start of the stage in which only the critic learns, the actor
    frozen: a stage started from a distillation inherits a critic of returns under the
    teacher's actions, whose advantages would first move the actor at random."""
    torch_threads: int = 0
    """Torch intra-op threads while learning, when the workers wait for the learner (0: every
    core this process may use, 1.6x one on 2 cores); collection runs torch on one thread,
    beside the workers."""
    progress: bool = True
    """Show a progress bar."""


PAPER_TASK = TaskConfig()
OURS_TASK = TaskConfig(
    shapes=SHAPES,
    scale_range=(0.3, 1.25),
    hand_randomisation=0.5,
    offset_jitter_m=0.01,
)

OURS_GRIP = TrainConfig(
    name="ours-grip",
    setting="ours-grip",
    task=OURS_TASK,
    ppo=PPOConfig(learning_rate=5e-5),
    total_steps=1_100_000,
    max_minutes=12.0,
    init_from="ours",
)

OURS_STAGE2 = TrainConfig(
    name="ours",
    setting="ours",
    task=OURS_TASK,
    total_steps=2_000_000,
    max_minutes=22.0,
    init_from="paper-ours",
)

OURS_WRAP = replace(
    OURS_GRIP,
    name="ours-wrap",
    ppo=PPOConfig(learning_rate=2e-5),
    max_minutes=10.0,
    seed=1,
    init_from="ours-grip",
)

SIZES_GRIP = replace(OURS_GRIP, name="sizes-grip", max_minutes=13.0, init_from="sizes")


def from_sizes_grip(name: str, setting: str, scale_range: tuple[float, float], minutes: float) -> TrainConfig:
    """A stage from the sizes-grip run over one lambda range, seed 1: the default's runs
    outside its core band (the size-band teacher, teachers/size-bands.md)."""
    task = replace(OURS_TASK, scale_range=scale_range)
    return replace(
        SIZES_GRIP,
        name=name,
        setting=setting,
        task=task,
        max_minutes=minutes,
        seed=1,
        init_from="sizes-grip",
    )


SMALL = from_sizes_grip("small", "pinch", (0.25, 0.47), 12.0)

# The default policy's task: every object form (the paper's lambda forms and sized primitives,
# upright and lying), every hand of the service's range (whole and per finger), each size
# with its own reward (pinched objects: pinch; above the band: ours-track).
GENERAL_TASK = TaskConfig(
    shapes=SHAPES,
    scale_range=(0.25, 1.35),
    hand_randomisation=0.75,
    finger_scale_range=(0.6, 1.5),
    uniform_hand_share=0.5,
    offset_jitter_m=0.01,
    pinch_setting="pinch",
    large_setting="ours-track",
    sized_share=0.4,
    procedural_share=0.2,
    approach_share=0.3,
)
GENERAL_DISTIL = TrainConfig(
    name="general-distil",
    setting="ours-grip",
    task=GENERAL_TASK,
    obs_layout="general",
    teacher="size-bands",
    own_on_meshes=True,
    imitation_critic=False,  # the chain ends here; the general preset warms its critic up
    # 3 passes of the memory an update, and 480 updates however long the machine takes
    # (docs/TRAINING.md "The chain's minutes").
    ppo=PPOConfig(epochs=3),
    total_steps=2_764_800,
    max_minutes=0.0,
)
GENERAL = replace(
    GENERAL_DISTIL,
    name="general",
    teacher="",
    ppo=PPOConfig(learning_rate=3e-5),
    critic_warmup=15,  # general-distil leaves its critic untrained
    total_steps=6_000_000,
    max_minutes=35.0,
    init_from="general-distil",
)

# The four Table 2 runs share one budget, so that their return curves (Fig. 6) compare.
ABLATION = TrainConfig(task=PAPER_TASK, total_steps=420_000, max_minutes=8.0)

SMOKE = TrainConfig(
    name="smoke",
    task=PAPER_TASK,
    num_envs=4,
    num_workers=0,
    total_steps=2_880,
    hidden=(64, 64),
    checkpoint_every=1,
    progress=False,
)
SMOKE_DISTIL = replace(
    SMOKE,
    name="smoke-distil",
    obs_layout="general",
    teacher="size-bands",
    task=replace(GENERAL_TASK, shapes=("sphere",)),
    total_steps=2 * 4 * 180,
)

PRESETS: dict[str, tuple[str, TrainConfig]] = {
    "ours": (
        "Stage 2: all shapes, wide scales, randomised hands, eq. 5 weights (22 min).",
        # Stage 2 of a curriculum: stage 1 is the paper-ours run (spheres, 8 min), whose
        # grasp this run widens to every shape, size and hand within the 30-minute budget.
        OURS_STAGE2,
    ),
    "ours-grip": (
        "Stage 3: the ours run's grasp fine-tuned with the hold and penetration terms.",
        # Starts from the ours run (stage 2) at half its step size: the terms beyond the
        # paper change the grasp only where it fails the physical checks.
        OURS_GRIP,
    ),
    "ours-wrap": (
        "Stage 4: the ours-grip grasp fine-tuned with the current wrist placement.",
        # The three earlier stages were trained with the wrist placement that put small
        # objects 3 mm under the palm (docs/DESIGN.md "Wrist"); this one, at a fifth of the
        # ours run's step size, adapts the grasp to the wrap's depth: the default's run inside its size
        # band for the standard hand (the size-band teacher).
        OURS_WRAP,
    ),
    "sizes": (
        "Stage 2 with the current wrist: every shape, size and hand, from paper-ours (13 min).",
        # The first stage of the chain trained from the start with the current wrist placement.
        # With sizes-grip, the default's policy outside its core size band (the size-band teacher).
        replace(OURS_STAGE2, name="sizes", max_minutes=13.0),
    ),
    "sizes-grip": (
        "Stage 3 with the current wrist: the sizes grasp with the hold and penetration terms.",
        # paper-ours (3.3 min) + sizes (13 min) + this (13 min): 29.4 min in all on 2 cores.
        SIZES_GRIP,
    ),
    "sizes-all": (
        "Stage 3 with the current wrist over every size, each with its own reward (11 min).",
        # As sizes-grip, over lambda [0.25, 1.35], with the pinch setting for the objects the
        # wrist pinches and ours-track above the band, so that one network learns all three
        # (TaskConfig.pinch_setting, large_setting). Stage 3 of the 30-minute chain
        # (docs/TRAINING.md): 10.6 min when its step count stopped it.
        replace(
            SIZES_GRIP,
            name="sizes-all",
            task=replace(
                OURS_TASK, scale_range=(0.25, 1.35), pinch_setting="pinch", large_setting="ours-track"
            ),
        ),
    ),
    "sizes-all-pinch": (
        "The sizes-all grasp's pinch trained 2.9 min more: the 30-minute chain's last stage.",
        # From sizes-all with the small preset's task and setting; composed below the band
        # with sizes-all everywhere else (docs/TRAINING.md "The 30-minute chain").
        replace(SMALL, name="sizes-all-pinch", max_minutes=2.9, init_from="sizes-all"),
    ),
    "hands": (
        "The ours-wrap grasp fine-tuned on smaller, larger and uneven hands (8 min).",
        # From the ours-wrap run: three episodes in four get a randomised hand, six
        # in ten of those a whole hand of one scale; lambda only over the band where the
        # default uses this run, for the hands other than the standard one (the size-band teacher).
        replace(
            OURS_WRAP,
            name="hands",
            task=replace(OURS_TASK, scale_range=(0.45, 1.1), hand_randomisation=0.75, uniform_hand_share=0.6),
            max_minutes=8.0,
            seed=2,
            init_from="ours-wrap",
        ),
    ),
    "small": (
        "The sizes-grip grasp made a pinch for the objects below lambda 0.475 (12 min).",
        # From the sizes-grip run with the pinch setting, over the sizes that the
        # wrist pinches (wrist.py).
        SMALL,
    ),
    "small-refine": (
        "The small run's pinch trained 8 min more, seed 2.",
        # The default's policy below its core band (the size-band teacher).
        replace(SMALL, name="small-refine", max_minutes=8.0, seed=2, init_from="small"),
    ),
    "large": (
        "The sizes-grip grasp fine-tuned on the objects above lambda 1.05 (10 min).",
        # From sizes-grip with half the adaptive weight (ours-track), lambda in [1.05, 1.35]:
        # the default's policy above its core band for the standard hand (the size-band teacher).
        from_sizes_grip("large", "ours-track", (1.05, 1.35), 10.0),
    ),
    "general-distil": (
        "The default: one network distils the size-band policy by DAgger over the general task"
        " and its own held grasps on meshes (56 min on 2 cores).",
        # The teacher is the size-band composition shipped before one network did; its states
        # are the general task's, which widens it (docs/TRAINING.md "Distillation").
        GENERAL_DISTIL,
    ),
    "general": (
        "PPO over every object form and hand, from general-distil (not yet in the default's chain).",
        # Measured: over 180 updates (21 min) from a 10-minute distillation its training episodes
        # fell from 56% to 28% hold (docs/TRAINING.md "The default chain"), so the default's
        # chain ends at the distillation until this stage improves on it.
        GENERAL,
    ),
    "paper-ours": (
        "Table 2 ablation: spheres, lambda in [0.5, 1], eq. 5 weights.",
        replace(ABLATION, name="paper-ours", setting="ours"),
    ),
    "paper-imitation": (
        "Table 2 ablation: imitation only (w^I = 1, w^G = 0).",
        replace(ABLATION, name="paper-imitation", setting="imitation"),
    ),
    "paper-adaptation": (
        "Table 2 ablation: adaptation only (w^I = 0, w^G = 1).",
        replace(ABLATION, name="paper-adaptation", setting="adaptation"),
    ),
    "paper-deepmimic": (
        "Table 2 ablation: DeepMimic, w^I = w^G = 1 throughout.",
        replace(ABLATION, name="paper-deepmimic", setting="deepmimic"),
    ),
    "smoke": ("CI smoke run: a few thousand steps on spheres.", SMOKE),
    "smoke-distil": (
        "CI smoke of a distillation stage: the general layout, a shipped teacher, a few steps.",
        SMOKE_DISTIL,
    ),
    "smoke-general": (
        "CI smoke of a PPO stage from smoke-distil.",
        replace(SMOKE_DISTIL, name="smoke-general", teacher="", init_from="smoke-distil"),
    ),
}


# Chains: one command trains a shipped policy from a clean tree (``mimicgrasp-train default``),
# stage after stage; each stage is a preset, and each after the first starts from the one
# before it (init_from names it). The last stage's network is the policy.
CHAINS: dict[str, tuple[str, tuple[str, ...]]] = {
    "default": (
        "The default policy: general-distil (56 min on 2 cores); evaluated and exported.",
        ("general-distil",),
    ),
    "smoke-chain": (
        "CI smoke of the chain: a distillation and a PPO stage of a few steps each.",
        ("smoke-distil", "smoke-general"),
    ),
}

# Fields that say where and how a run was watched, not what it learned; and where it started,
# its lineage (a preset names the preset it starts from; a shipped run's card and
# docs/TRAINING.md say which run that was).
RUN_ONLY_FIELDS = ("name", "out_dir", "checkpoint_every", "resume", "progress", "torch_threads", "init_from")


def preset_of(run_config: dict[str, object]) -> str | None:
    """The preset that a run's config (an exported policy's ``training_config``) is, apart
    from the fields of RUN_ONLY_FIELDS; None if it is none of them."""

    def learned(cfg: dict[str, object]) -> dict[str, object]:
        return {k: v for k, v in cfg.items() if k not in RUN_ONLY_FIELDS}

    try:  # a run older than a field has that field's default
        complete = asdict(config_from_json(dict(run_config)))
    except (TypeError, KeyError):  # a field this version no longer has, or not a config
        return None
    target = learned(json.loads(json.dumps(complete)))
    for name, (_, cfg) in PRESETS.items():
        if learned(json.loads(json.dumps(asdict(cfg)))) == target:
            return name
    return None


# Teachers of distillation stages, by name: the size-band composition that was the default
# before one network was (five runs chosen by lambda and hand; its card is beside it).
TEACHERS = Path(__file__).parent / "teachers"


def teacher_path(name: str) -> Path:
    """The policy file a stage's ``teacher`` names: one of TEACHERS, else a path."""
    own = TEACHERS / f"{name}.onnx"
    return own if own.exists() else Path(name)


def load_teacher(path: str | Path) -> OnnxPolicy:
    """A teacher's policy (TEACHERS or a path), its physics step not checked: it labels
    states at the control rate, and may have been trained at another step (docs/TRAINING.md
    "Distillation")."""
    return OnnxPolicy(path, unchecked=PHYSICS_KEYS)


def init_checkpoint(cfg: TrainConfig) -> Path | None:
    """The checkpoint ``cfg.init_from`` names: a preset's run folder under ``cfg.out_dir``, or
    a path; None when the run starts from scratch."""
    if not cfg.init_from:
        return None
    if cfg.init_from in PRESETS:
        return Path(cfg.out_dir) / PRESETS[cfg.init_from][1].name / "checkpoint.pt"
    return Path(cfg.init_from)


def with_overrides(cfg: TrainConfig, **kw: object) -> TrainConfig:
    return replace(cfg, **kw)  # type: ignore[arg-type]


def config_from_json(data: dict[str, Any]) -> TrainConfig:
    """The TrainConfig that ``asdict`` (a run's config.json) wrote; lists become tuples again."""

    def fields(d: dict[str, Any]) -> dict[str, Any]:
        return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

    rest = {k: v for k, v in data.items() if k not in ("task", "ppo")}
    return TrainConfig(task=TaskConfig(**fields(data["task"])), ppo=PPOConfig(**data["ppo"]), **fields(rest))
