"""``StandinV2FeatureSource``: stand-in CrossTask features from persistent object states (stand-in v2).

A second stand-in generator, structurally different from :mod:`ddn_rl.data.standin` (v1). Where v1
keeps a continuous latent state that every step pushes through a leaky ``tanh`` recurrence (so an
early step's effect fades), v2 keeps a **discrete world of object-state variables that steps set and
that stay set** (``docs/standin_features.md``, "Stand-in v2"):

* each task has 8-24 state variables (14-24 for CrossTask's 3-11 steps: "egg cracked", "pan hot"):
  every step owns two of them and sets them (to 1; idempotent on repeats), and may also *assign* a
  few task-shared variables (to 0 or 1: "hands clean", "lid open"); a value persists until a step
  assigns it again, so the goal observation encodes everything done, however long ago;
* **preconditions** come from the annotation release: a step requires the main variable of the steps
  that, in the videos of its task, usually come before it (:func:`transition_statistics`,
  :func:`derive_preconditions`); performed while one of them has not been done yet, its own
  variables are only set to a weak value and its appearance is a different, "fumbled" one;
* per video: a scene (task mean + variation), camera shots, a rotation of the content space, a
  lighting gain and an exposure shift, a motion speed (how fast the after-state appears inside a
  step), a clock offset of the annotation, an ambience and a fractional audio lag; per second a
  counter-based logistic noise (:func:`counter_logistic`), so any subset of seconds equals the same
  rows of a full render (up to float32 rounding of the matrix products);
* I3D (0-1023) and ResNet (1024-3071) are post-ReLU (exact zeros, sparse, non-negative) with
  different thresholds and content weights; audio (3072-3199) is a signed, soft-clipped embedding of
  its own latent (ambience + the sound of the verb), not of the visual content.

Everything is a function of ``(seed, video id)``, the video's annotation and the release's
step-ordering statistics (the ``videos`` given at construction).

Examples:
    >>> import numpy as np
    >>> from ddn_rl.data.annotations import Segment, Task, VideoAnnotation
    >>> tasks = {"1": Task("1", "toy", ("crack egg", "heat pan", "fry egg"))}
    >>> history = [VideoAnnotation("1", f"h{i}", (Segment(1, 0, 2), Segment(2, 3, 5), Segment(3, 6, 9)))
    ...            for i in range(5)]
    >>> source = StandinV2FeatureSource(tasks, history, seed=0)
    >>> source.preconditions["1"]  # step -> the steps it requires (from the order statistics)
    {1: (), 2: (1,), 3: (2, 1)}
    >>> video = VideoAnnotation("1", "vid_a", (Segment(1, 2.0, 6.0), Segment(3, 8.0, 12.5)))
    >>> x = source.read(video, np.array([3, 10, 14]))
    >>> x.shape, x.dtype, bool((x[:, :3072] >= 0).all()), bool((x[:, :3072] == 0).any())
    ((3, 3200), dtype('float32'), True, True)
    >>> bool(np.allclose(x[1], source.read(video, np.array([10]))[0], atol=1e-5))  # on demand = same rows
    True
    >>> source.met(video)  # step 3 without step 2 done: its preconditions are not met
    (True, False)
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .features import BLOCKS, FEATURE_DIM, FeatureSource

if TYPE_CHECKING:
    from .annotations import Task, VideoAnnotation

#: Bumped whenever v2's generative model changes (it is part of the cache key, with the parameters' digest).
RENDERER_VERSION = 1

_VISUAL = ("i3d", "resnet")
_VIS_END = BLOCKS["resnet"][1]  # 3072: the visual columns are 0..3071, audio 3072..3199


@dataclass(frozen=True)
class StandinV2Parameters:
    """Every constant of v2's generative model (reasons in ``docs/standin_features.md``, "Stand-in v2").

    Nothing here was tuned on a planner's or a baseline's result. Content weights are the
    pre-activation standard deviation a unit-RMS latent group contributes to a column.
    """

    # ---- latent sizes
    scene_dim: int = 24
    state_dim: int = 64
    appearance_dim: int = 32
    #: audio latent: ambience (this many dims) and the sound of the action (as many again)
    audio_dim: int = 16
    # ---- the object-state world
    #: variables each step owns and sets (the first is its "main" variable, the one others may require)
    own_vars: int = 2
    #: task-shared variables: 24 - 2K clipped to this range (K = number of steps): 14..24 variables per task
    shared_vars: tuple[int, int] = (2, 8)
    max_vars: int = 24
    #: chance that a step assigns a given shared variable; the value assigned is 0 or 1 (fair coin)
    shared_write_prob: float = 0.25
    #: per-video chance that a shared variable starts at the other value than the task's default
    initial_flip: float = 0.1
    #: a typical mid-video state has this many variables set; variable embeddings are N(0, I / this)
    typical_set: int = 8
    #: weight of the name-derived part (shared across tasks) against the task-specific part
    name_share: float = 0.7
    # ---- preconditions from the release's order statistics
    #: a required step must come first in at least this share of the videos containing both steps
    precedence_threshold: float = 0.75
    #: ... and the two must co-occur in at least max(min_support, support_fraction * videos with the step)
    min_support: int = 3
    support_fraction: float = 0.5
    max_preconditions: int = 3
    #: the value a step sets its own variables to when its preconditions are not met (else 1)
    weak_effect: float = 0.4
    #: weight of the step's "fumble" appearance mixed into a performance without its preconditions
    fumble: float = 1.0
    # ---- performances
    #: per-performance deviation of the appearance / of the sound, relative to the prototype
    appearance_variation: float = 1.0
    sound_variation: float = 0.5
    # ---- per video
    scene_spread: float = 0.6
    #: camera shots: cuts form a Poisson process with this mean shot length (s); each shot offsets the scene
    shot_length: float = 25.0
    shot_spread: float = 0.4
    #: content-space rotation: this many random plane rotations with N(0, camera_angle) angles (radians)
    camera_planes: int = 12
    camera_angle: float = 0.3
    #: motion speed s, log-uniform: inside a step the after-state appears as 1 - (1 - tau)**s
    speed_range: tuple[float, float] = (0.5, 3.0)
    #: true step times = annotated + a per-video clock offset U(-c, c) + per-boundary N(0, jitter^2)
    clock_shift: float = 0.75
    boundary_jitter: float = 0.5
    min_duration: float = 0.25
    #: the audio hears the world at t + lag, lag ~ U(-audio_lag, audio_lag) seconds (fractional)
    audio_lag: float = 2.5
    #: background seconds after the last annotated end, an integer uniform in this range
    tail_seconds: tuple[int, int] = (2, 12)
    #: log-normal visual lighting gain / audio loudness (std of the log) and exposure shift of the thresholds
    lighting: float = 0.2
    loudness: float = 0.3
    exposure: float = 0.2
    ambience_spread: float = 1.0
    # ---- per second
    #: logistic jitter of every latent coordinate (hand motion, occlusion), unit-variance scale
    latent_jitter: float = 0.3
    #: per block: content weights of (scene, state, appearance, state change) for the visual blocks
    weights: dict = field(
        default_factory=lambda: {"i3d": (0.4, 0.5, 1.0, 0.8), "resnet": (1.0, 1.0, 0.4, 0.2)}
    )
    #: audio: weights of (ambience, sound)
    audio_weights: tuple[float, float] = (1.0, 0.8)
    #: per-column sensor noise std (logistic) per block
    noise: dict = field(default_factory=lambda: {"i3d": 0.8, "resnet": 0.6, "audio": 1.0})
    #: ReLU threshold of the visual blocks, in units of the block's nominal pre-activation std
    threshold: dict = field(default_factory=lambda: {"i3d": 0.6, "resnet": 0.2})

    @property
    def visual_dim(self) -> int:
        return self.scene_dim + 2 * self.state_dim + self.appearance_dim

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


# ---- deterministic randomness ----------------------------------------------------------------------------
def _seed_words(*parts) -> list[int]:
    """Four 32-bit words from BLAKE2b of ``parts`` (a stable, process-independent seed)."""
    text = "\x1f".join(str(p) for p in ("ddn_rl-standin-v2", *parts))
    digest = hashlib.blake2b(text.encode(), digest_size=16).digest()
    return [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]


def _stream(*parts) -> np.random.Generator:
    """An independent PCG64 stream per purpose, seeded by a hash of ``parts``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(_seed_words(*parts))))


def _key64(*parts) -> np.uint64:
    w = _seed_words(*parts)
    return np.uint64(w[0] | (w[1] << 32))


_C_SECOND = np.uint64(0xD1B54A32D192ED03)
_C_COLUMN = np.uint64(0xAEF17502108EF2D9)
_M1 = np.uint64(0xFF51AFD7ED558CCD)
_M2 = np.uint64(0xC4CEB9FE1A85EC53)
_S33 = np.uint64(33)
#: the standard logistic's quantiles at the 65,536 midpoints (k + 1/2) / 2^16, scaled to unit variance
_LOGIT_TABLE = (lambda u: (np.log(u / (1.0 - u)) * math.sqrt(3.0) / math.pi).astype(np.float32))(
    (np.arange(1 << 16, dtype=np.float64) + 0.5) / (1 << 16)
)


def _fmix64_inplace(x: np.ndarray) -> None:
    """MurmurHash3's 64-bit finaliser (a bijection of uint64 with full avalanche), in place."""
    x ^= x >> _S33
    x *= _M1
    x ^= x >> _S33
    x *= _M2
    x ^= x >> _S33


def counter_logistic(key: int | np.uint64, seconds: np.ndarray, dim: int) -> np.ndarray:
    """Unit-variance logistic noise ``[len(seconds), dim]`` (float32): row ``t`` depends only on ``(key, t)``.

    Counter-based: MurmurHash3's finaliser of ``key + t * C1 + c * C2`` gives 64 bits per quadruple ``c``
    of columns; each of its four 16-bit fields (little-endian order) indexes a table of the logistic
    quantiles at ``(k + 1/2) / 2^16`` (heavier tails than a normal, |x| <= 6.5; 65,536 levels).

    Examples:
        >>> a = counter_logistic(3, np.array([0, 4, 9]), 6)
        >>> bool(np.array_equal(a[1], counter_logistic(3, np.array([4]), 6)[0]))
        True
        >>> x = counter_logistic(3, np.arange(400), 1000)
        >>> abs(float(x.std()) - 1.0) < 0.01, abs(float(x.mean())) < 0.01
        (True, True)
    """
    quads = (dim + 3) // 4
    t = np.asarray(seconds, dtype=np.int64).reshape(-1).astype(np.uint64)
    with np.errstate(over="ignore"):
        x = (t * _C_SECOND + np.uint64(key))[:, None] + np.arange(quads, dtype=np.uint64)[None, :] * _C_COLUMN
        _fmix64_inplace(x)
    fields = x.astype("<u8", copy=False).view("<u2")  # [n, 4 * quads]
    return _LOGIT_TABLE[fields[:, :dim]]


def _name_words(name: str) -> list[str]:
    """Lower-case tokens of a step name; ``_`` splits compounds; a few function words are dropped."""
    drop = {"a", "an", "the", "on", "in", "into", "onto", "from", "to", "of", "upon", "with", "and", "off", "out", "up"}
    words = [w for w in name.lower().replace("_", " ").split() if w not in drop]
    return words or [name.lower().strip() or "_"]


# ---- order statistics and preconditions ---------------------------------------------------------------------
@dataclass(frozen=True)
class OrderStatistics:
    """Step-order counts of one task over its annotated videos (steps are 1-based; arrays 0-based).

    ``videos``: videos counted; ``occurs[b]``: videos containing step b; ``both[a, b]``: videos containing
    a and b; ``before[a, b]``: videos in which a's first occurrence precedes b's; ``transitions[a, b]``:
    times a segment of step a is directly followed by one of step b (a != b).
    """

    videos: int
    occurs: np.ndarray
    both: np.ndarray
    before: np.ndarray
    transitions: np.ndarray

    def precedence(self) -> np.ndarray:
        """``before / both`` (0 where the two never co-occur)."""
        return np.divide(self.before, self.both, out=np.zeros(self.both.shape), where=self.both > 0)


def transition_statistics(videos: Iterable[VideoAnnotation], num_steps: int) -> OrderStatistics:
    """Count the step-order statistics of ``videos`` (all of one task) with ``num_steps`` steps.

    Examples:
        >>> from ddn_rl.data.annotations import Segment, VideoAnnotation
        >>> v = VideoAnnotation("1", "a", (Segment(2, 0, 1), Segment(1, 2, 3), Segment(2, 4, 5)))
        >>> s = transition_statistics([v], 2)
        >>> s.before.tolist(), s.transitions.tolist()
        ([[0, 0], [1, 0]], [[0, 1], [1, 0]])
    """
    k = num_steps
    occurs = np.zeros(k, dtype=np.int64)
    both = np.zeros((k, k), dtype=np.int64)
    before = np.zeros((k, k), dtype=np.int64)
    transitions = np.zeros((k, k), dtype=np.int64)
    n = 0
    for video in videos:
        steps = [s.step - 1 for s in video.segments]
        if not steps:
            continue
        n += 1
        first: dict[int, int] = {}
        for pos, s in enumerate(steps):
            first.setdefault(s, pos)
        present = np.array(sorted(first))
        occurs[present] += 1
        both[np.ix_(present, present)] += 1
        for a in present:
            for b in present:
                if first[a] < first[b]:
                    before[a, b] += 1
        for a, b in zip(steps[:-1], steps[1:]):
            if a != b:
                transitions[a, b] += 1
    np.fill_diagonal(both, 0)
    return OrderStatistics(n, occurs, both, before, transitions)


def derive_preconditions(stats: OrderStatistics, params: StandinV2Parameters) -> dict[int, tuple[int, ...]]:
    """Step -> the steps whose main variable it requires (1-based), from the order statistics.

    Step ``a`` is a candidate for ``b`` if the two co-occur in at least ``max(min_support,
    support_fraction * occurs[b])`` videos and ``a`` comes first in at least ``precedence_threshold`` of
    them. Candidates are ranked by direct transitions ``a -> b`` (then by ``before[a, b]``, then by step
    number) and at most ``max_preconditions`` are kept, skipping any that would close a cycle (so some
    order satisfies every precondition).

    Examples:
        >>> from ddn_rl.data.annotations import Segment, VideoAnnotation
        >>> order = [(1, 2, 3)] * 4 + [(2, 1, 3)]
        >>> vids = [VideoAnnotation("1", str(i), tuple(Segment(s, j, j + 1) for j, s in enumerate(o)))
        ...         for i, o in enumerate(order)]
        >>> derive_preconditions(transition_statistics(vids, 3), StandinV2Parameters())
        {1: (), 2: (1,), 3: (2, 1)}
    """
    p = params
    k = len(stats.occurs)
    prec = stats.precedence()
    candidates = []
    for b in range(k):
        need = max(p.min_support, p.support_fraction * stats.occurs[b])
        for a in range(k):
            if a != b and stats.both[a, b] >= need and prec[a, b] >= p.precedence_threshold:
                candidates.append((-int(stats.transitions[a, b]), -int(stats.before[a, b]), a, b))
    candidates.sort()
    required: dict[int, list[int]] = {b: [] for b in range(k)}

    def reaches(src: int, dst: int) -> bool:  # is dst required (transitively) by ... src's requirements
        stack, seen = [src], set()
        while stack:
            node = stack.pop()
            if node == dst:
                return True
            if node not in seen:
                seen.add(node)
                stack.extend(required[node])
        return False

    for _, _, a, b in candidates:
        if len(required[b]) < p.max_preconditions and not reaches(a, b):
            required[b].append(a)
    return {b + 1: tuple(a + 1 for a in required[b]) for b in range(k)}


# ---- the per-task and per-video models -----------------------------------------------------------------------
@dataclass
class _TaskModel:
    num_vars: int
    embedding: np.ndarray  # [num_vars, state_dim]
    own: np.ndarray  # [K, own_vars] variable indices; own[k, 0] is step k+1's main variable
    writes: list[tuple[np.ndarray, np.ndarray]]  # per step: (shared variable indices, values)
    shared: np.ndarray  # indices of the shared variables
    shared_init: np.ndarray  # the task's default initial values of the shared variables
    appearance: np.ndarray  # [K, appearance_dim] prototypes
    fumble: np.ndarray  # [K, appearance_dim]
    sound: np.ndarray  # [K, audio_dim]
    scene: np.ndarray  # [scene_dim]
    ambience: np.ndarray  # [audio_dim]
    preconditions: dict[int, tuple[int, ...]]


@dataclass
class _Video:
    num_seconds: int
    starts: np.ndarray  # true step times (float64)
    ends: np.ndarray
    speed: float
    values: np.ndarray  # [n_segments + 1, num_vars]: before the first step ... after the last
    met: np.ndarray  # [n_segments] bool
    state: np.ndarray  # [n_segments + 1, state_dim] = values @ embedding
    appearance: np.ndarray  # [n_segments, appearance_dim]
    sound: np.ndarray  # [n_segments, audio_dim]
    scene: np.ndarray  # [scene_dim]
    cuts: np.ndarray  # shot cut times
    shots: np.ndarray  # [len(cuts) + 1, scene_dim] per-shot scene offsets
    planes: np.ndarray  # [visual_dim, 2 * camera_planes] orthonormal; the camera is h -> h + h U (B - I) U^T
    blocks: np.ndarray  # [2 * camera_planes, 2 * camera_planes]: B - I
    gain: float
    loudness: float
    exposure: float
    audio_lag: float
    ambience: np.ndarray
    noise_key: np.uint64
    jitter_key: np.uint64


class StandinV2FeatureSource(FeatureSource):
    """Stand-in features v2 (persistent object states with preconditions), rendered on demand.

    Args:
        tasks: the release's primary tasks (step names give variables, appearances and sounds).
        videos: the annotated videos whose step order defines the preconditions (the whole release:
            ``release.videos``); videos of tasks not in ``tasks`` are ignored. Without videos no step
            has preconditions.
        seed: the renderer seed (``data.standin_seed``).
        params: the model's constants (:class:`StandinV2Parameters`).
    """

    name = "standin_v2"

    def __init__(
        self,
        tasks: dict[str, Task],
        videos: Iterable[VideoAnnotation] = (),
        seed: int = 0,
        params: StandinV2Parameters | None = None,
    ):
        self.tasks = tasks
        self.seed = int(seed)
        self.params = p = params or StandinV2Parameters()
        by_task: dict[str, list] = {t: [] for t in tasks}
        for v in videos:
            if v.task in by_task:
                by_task[v.task].append(v)
        self.statistics = {t: transition_statistics(by_task[t], tasks[t].num_steps) for t in tasks}
        self.preconditions = {t: derive_preconditions(self.statistics[t], p) for t in tasks}
        # global projections of the latent content to the columns
        g = _stream(self.seed, "projection")
        dims = (p.scene_dim, p.state_dim, p.appearance_dim, p.state_dim)
        # (both divided by the block's nominal pre-activation std, so thresholds are in units of it)
        proj = np.zeros((p.visual_dim, _VIS_END))
        self._noise_scale = np.zeros(FEATURE_DIM, dtype=np.float32)
        self._vis_threshold = np.zeros(_VIS_END, dtype=np.float32)
        for block in _VISUAL:
            lo, hi = BLOCKS[block]
            nominal = math.sqrt(sum(w * w for w in p.weights[block]) * (1 + p.latent_jitter**2) + p.noise[block] ** 2)
            row = 0
            for dim, w in zip(dims, p.weights[block]):
                proj[row : row + dim, lo:hi] = g.standard_normal((dim, hi - lo)) * (w / math.sqrt(dim) / nominal)
                row += dim
            self._noise_scale[lo:hi] = p.noise[block] / nominal
            self._vis_threshold[lo:hi] = p.threshold[block]
        self.visual_projection = proj.astype(np.float32)
        a_lo, a_hi = BLOCKS["audio"]
        w_amb, w_snd = p.audio_weights
        nominal = math.sqrt((w_amb**2 + w_snd**2) * (1 + p.latent_jitter**2) + p.noise["audio"] ** 2)
        half = 0.5 / nominal  # audio = 2 L tanh(pre / (2 nominal))
        audio = np.concatenate([
            g.standard_normal((p.audio_dim, a_hi - a_lo)) * (w_amb / math.sqrt(p.audio_dim) * half),
            g.standard_normal((p.audio_dim, a_hi - a_lo)) * (w_snd / math.sqrt(p.audio_dim) * half),
        ])
        self.audio_projection = audio.astype(np.float32)
        self._noise_scale[a_lo:a_hi] = p.noise["audio"] * half
        self._words: dict[tuple[str, str], np.ndarray] = {}
        self._task_models: dict[str, _TaskModel] = {}
        self._last: tuple[tuple, _Video] | None = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_last"] = None
        return state

    # ---- seed-determined, per word and per task ---------------------------------------------------------------
    def _word(self, kind: str, word: str, dim: int) -> np.ndarray:
        key = (kind, word)
        if key not in self._words:
            self._words[key] = _stream(self.seed, "word", kind, word).standard_normal(dim)
        return self._words[key]

    def task_model(self, task: str) -> _TaskModel:
        """The task's state variables, effects, prototypes and preconditions."""
        if task in self._task_models:
            return self._task_models[task]
        if task not in self.tasks:
            raise KeyError(f"stand-in v2 renderer: unknown task {task}")
        p = self.params
        names = self.tasks[task].steps
        k = len(names)
        n_shared = int(np.clip(p.max_vars - p.own_vars * k, *p.shared_vars))
        n_vars = p.own_vars * k + n_shared
        g = _stream(self.seed, "task", task)
        alpha, beta = p.name_share, math.sqrt(1.0 - p.name_share**2)
        embedding = g.standard_normal((n_vars, p.state_dim))
        appearance = np.empty((k, p.appearance_dim))
        sound = np.empty((k, p.audio_dim))
        for i, name in enumerate(names):
            words = _name_words(name)
            # the main variable ("<object> <verb>ed") looks alike wherever a step of that name occurs
            main = sum(self._word("state", w, p.state_dim) for w in words) / math.sqrt(len(words))
            embedding[p.own_vars * i] = alpha * main + beta * embedding[p.own_vars * i]
            # appearance: the verb's motion and the objects' look; sound: the verb's
            verb, objects = words[0], words[1:]
            look = self._word("verb", verb, p.appearance_dim)
            if objects:
                things = sum(self._word("object", w, p.appearance_dim) for w in objects) / math.sqrt(len(objects))
                look = (look + things) / math.sqrt(2)
            appearance[i] = alpha * look + beta * g.standard_normal(p.appearance_dim)
            sound[i] = self._word("sound", verb, p.audio_dim)
        embedding /= math.sqrt(p.typical_set)
        own = np.arange(p.own_vars * k).reshape(k, p.own_vars)
        shared = np.arange(p.own_vars * k, n_vars)
        shared_init = (g.random(n_shared) < 0.5).astype(np.float64)
        writes = []
        for _ in range(k):
            mask = g.random(n_shared) < p.shared_write_prob
            values = (g.random(n_shared) < 0.5).astype(np.float64)
            writes.append((shared[mask], values[mask]))
        model = _TaskModel(
            num_vars=n_vars,
            embedding=embedding,
            own=own,
            writes=writes,
            shared=shared,
            shared_init=shared_init,
            appearance=appearance,
            fumble=g.standard_normal((k, p.appearance_dim)),
            sound=sound,
            scene=g.standard_normal(p.scene_dim),
            ambience=g.standard_normal(p.audio_dim),
            preconditions=self.preconditions.get(task, {i + 1: () for i in range(k)}),
        )
        self._task_models[task] = model
        return model

    def simulate(
        self, task: str, steps: Iterable[int], initial: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the object-state world: ``(values [n + 1, num_vars], met [n])`` for 1-based ``steps``.

        Rule: step ``b``'s preconditions are met iff every required step has been performed before
        (its main variable is above 0, fully or weakly set: weakness does not cascade). Its own
        variables become ``max(old, 1)`` if met, else ``max(old, weak_effect)`` (so repeats are
        idempotent, and a repeat with the preconditions met completes a weak effect); its shared
        variables are assigned their values in either case. ``initial``: the shared variables' start
        (default: the task's).
        """
        m = self.task_model(task)
        p = self.params
        values = np.zeros(m.num_vars)
        values[m.shared] = m.shared_init if initial is None else initial
        rows, met = [values.copy()], []
        for step in steps:
            i = int(step) - 1
            ok = all(values[m.own[r - 1, 0]] > 0.0 for r in m.preconditions[step])
            values[m.own[i]] = np.maximum(values[m.own[i]], 1.0 if ok else p.weak_effect)
            idx, val = m.writes[i]
            values[idx] = val
            rows.append(values.copy())
            met.append(ok)
        return np.stack(rows), np.array(met, dtype=bool)

    # ---- per video -------------------------------------------------------------------------------------------
    def _video(self, video: VideoAnnotation) -> _Video:
        ident = (video.task, video.vid, video.segments)
        if self._last is not None and self._last[0] == ident:
            return self._last[1]
        p = self.params
        m = self.task_model(video.task)
        vid = video.vid
        n_seg = len(video.segments)
        # the world: shared variables start at the task default, a few flipped in this video
        g = _stream(self.seed, "video", vid, "world")
        flips = g.random(len(m.shared)) < p.initial_flip
        values, met = self.simulate(video.task, video.steps, np.where(flips, 1.0 - m.shared_init, m.shared_init))
        # performances: appearance and sound deviate from the prototypes; unmet preconditions fumble
        g = _stream(self.seed, "video", vid, "performances")
        steps = np.array(video.steps, dtype=np.int64) - 1
        nu, nus, f = p.appearance_variation, p.sound_variation, p.fumble
        look = (m.appearance[steps] + nu * g.standard_normal((n_seg, p.appearance_dim))) / math.sqrt(1 + nu**2)
        look = np.where(met[:, None], look, (look + f * m.fumble[steps]) / math.sqrt(1 + f**2))
        sound = (m.sound[steps] + nus * g.standard_normal((n_seg, p.audio_dim))) / math.sqrt(1 + nus**2)
        # time: the true step times, the motion speed, the length
        g = _stream(self.seed, "video", vid, "time")
        shift = g.uniform(-p.clock_shift, p.clock_shift)
        starts = np.array([s.start for s in video.segments], dtype=np.float64)
        ends = np.array([s.end for s in video.segments], dtype=np.float64)
        starts = np.maximum.accumulate(np.maximum(starts + shift + p.boundary_jitter * g.standard_normal(n_seg), 0.0))
        ends = np.maximum(ends + shift + p.boundary_jitter * g.standard_normal(n_seg), starts + p.min_duration)
        speed = float(np.exp(g.uniform(*np.log(p.speed_range))))
        last_end = max((s.end for s in video.segments), default=0.0)
        num_seconds = int(math.ceil(last_end)) + int(g.integers(p.tail_seconds[0], p.tail_seconds[1] + 1))
        # appearance of the recording
        g = _stream(self.seed, "video", vid, "camera")
        scene = (m.scene + p.scene_spread * g.standard_normal(p.scene_dim)) / math.sqrt(1 + p.scene_spread**2)
        n_cuts_max = int(math.ceil(num_seconds / p.shot_length * 4)) + 4
        cuts = np.cumsum(g.exponential(p.shot_length, size=n_cuts_max))
        cuts = cuts[cuts < num_seconds]
        shots = p.shot_spread * g.standard_normal((len(cuts) + 1, p.scene_dim))
        # camera: rotations by N(0, camera_angle) in camera_planes mutually orthogonal random planes,
        # h -> h R with R = I + U (B - I) U^T (U: orthonormal plane bases, B: the 2x2 rotation blocks)
        planes = np.linalg.qr(g.standard_normal((p.visual_dim, 2 * p.camera_planes)))[0]
        blocks = np.zeros((2 * p.camera_planes, 2 * p.camera_planes))
        for i, theta in enumerate(p.camera_angle * g.standard_normal(p.camera_planes)):
            c, s_ = math.cos(theta), math.sin(theta)
            blocks[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[c - 1.0, s_], [-s_, c - 1.0]]
        gain = float(np.exp(p.lighting * g.standard_normal()))
        exposure = float(p.exposure * g.standard_normal())
        g = _stream(self.seed, "video", vid, "audio")
        lag = float(g.uniform(-p.audio_lag, p.audio_lag))
        loudness = float(np.exp(p.loudness * g.standard_normal()))
        spread = p.ambience_spread
        ambience = (m.ambience + spread * g.standard_normal(p.audio_dim)) / math.sqrt(1 + spread**2)
        info = _Video(
            num_seconds=num_seconds, starts=starts, ends=ends, speed=speed, values=values, met=met,
            state=values @ m.embedding, appearance=look, sound=sound, scene=scene, cuts=cuts, shots=shots,
            planes=planes.astype(np.float32), blocks=blocks.astype(np.float32), gain=gain, loudness=loudness,
            exposure=exposure, audio_lag=lag,
            ambience=ambience, noise_key=_key64(self.seed, "noise", vid), jitter_key=_key64(self.seed, "jitter", vid),
        )
        self._last = (ident, info)
        return info

    def _segments_at(self, v: _Video, t: np.ndarray):
        """For seconds ``[t, t + 1)``: (state rows before/after, progress gamma, segment index, overlap)."""
        centre = t + 0.5
        n = len(v.starts)
        if n == 0:
            zeros = np.zeros(len(t), dtype=np.int64)
            return zeros, zeros, np.zeros(len(t)), zeros, np.zeros(len(t))
        j = np.searchsorted(v.starts, centre, side="right") - 1  # the latest step begun by the centre
        begun = j >= 0
        jc = np.clip(j, 0, n - 1)
        start, end = v.starts[jc], v.ends[jc]
        tau = np.clip((centre - start) / (end - start), 0.0, 1.0)
        gamma = np.where(begun, 1.0 - (1.0 - tau) ** v.speed, 0.0)
        before = np.where(begun, jc, 0)
        after = np.where(begun, jc + 1, 0)
        overlap = np.clip(np.minimum(t + 1.0, end) - np.maximum(t, start), 0.0, 1.0) * begun
        return before, after, gamma, jc, overlap

    def state_values(self, video: VideoAnnotation, seconds: np.ndarray) -> np.ndarray:
        """The object-state variables ``[len(seconds), num_vars]`` as visible at the given seconds."""
        v = self._video(video)
        before, after, gamma, _, _ = self._segments_at(v, np.asarray(seconds, dtype=np.float64))
        return v.values[before] + gamma[:, None] * (v.values[after] - v.values[before])

    def met(self, video: VideoAnnotation) -> tuple[bool, ...]:
        """Per annotated segment: whether the step's preconditions were met when it was performed."""
        return tuple(bool(x) for x in self._video(video).met)

    def camera(self, video: VideoAnnotation, visual: np.ndarray) -> np.ndarray:
        """The video's camera (an orthogonal map of the visual content space) applied to ``visual`` rows."""
        v = self._video(video)
        return visual + ((visual @ v.planes) @ v.blocks) @ v.planes.T

    def latent(self, video: VideoAnnotation, seconds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(visual [n, scene | state | appearance | change], audio [n, ambience | sound])`` (float32),
        before the camera rotation, jitter included. Defined for any integer second."""
        v = self._video(video)
        p = self.params
        secs = np.asarray(seconds, dtype=np.int64).reshape(-1)
        t = secs.astype(np.float64)
        before, after, gamma, jc, overlap = self._segments_at(v, t)
        delta = v.state[after] - v.state[before]
        state = v.state[before] + gamma[:, None] * delta
        change = delta * (4.0 * gamma * (1.0 - gamma))[:, None]  # visible while the change is under way
        look = overlap[:, None] * v.appearance[jc] if len(v.starts) else np.zeros((len(t), p.appearance_dim))
        scene = v.scene + v.shots[np.searchsorted(v.cuts, t + 0.5, side="right")]
        visual = np.concatenate([scene, state, look, change], axis=1).astype(np.float32)
        # audio hears the action at t + lag
        _, _, _, ja, overlap_a = self._segments_at(v, t + v.audio_lag)
        heard = overlap_a[:, None] * v.sound[ja] if len(v.starts) else np.zeros((len(t), p.audio_dim))
        audio = np.concatenate([np.broadcast_to(v.ambience, heard.shape), heard], axis=1).astype(np.float32)
        jitter = counter_logistic(v.jitter_key, secs, p.visual_dim + 2 * p.audio_dim)
        jitter *= np.float32(p.latent_jitter)
        visual += jitter[:, : p.visual_dim]
        audio += jitter[:, p.visual_dim :]
        return visual, audio

    # ---- FeatureSource interface -----------------------------------------------------------------------------
    def num_seconds(self, video: VideoAnnotation) -> int:
        return self._video(video).num_seconds

    def read(self, video: VideoAnnotation, seconds: np.ndarray) -> np.ndarray:
        v = self._video(video)
        seconds = np.asarray(seconds, dtype=np.int64).reshape(-1)
        if seconds.size and (seconds.min() < 0 or seconds.max() >= v.num_seconds):
            raise ValueError(
                f"stand-in v2 video {video.vid}: seconds {seconds.min()}..{seconds.max()} requested, "
                f"it has {v.num_seconds}"
            )
        visual, audio = self.latent(video, seconds)
        out = counter_logistic(v.noise_key, seconds, FEATURE_DIM)
        out *= self._noise_scale  # per column: noise std / nominal std (audio: halved for the tanh)
        vis, aud = out[:, :_VIS_END], out[:, _VIS_END:]
        vis += self.camera(video, visual) @ self.visual_projection  # projection pre-divided by the nominal std
        vis -= self._vis_threshold - np.float32(v.exposure)
        np.maximum(vis, np.float32(0.0), out=vis)
        vis *= np.float32(v.gain)
        aud += audio @ self.audio_projection
        np.tanh(aud, out=aud)
        aud *= np.float32(2.0 * v.loudness)
        return out

    def preconditions_digest(self) -> str:
        table = {t: {str(k): list(r) for k, r in pre.items()} for t, pre in sorted(self.preconditions.items())}
        return hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:12]

    def fingerprint(self) -> str:
        return (
            f"standin_v2:renderer={RENDERER_VERSION}:seed={self.seed}:params={self.params.digest()}"
            f":preconditions={self.preconditions_digest()}:numpy={np.__version__}"
        )

    def describe(self) -> str:
        return (
            f"stand-in v2 features (object-state renderer v{RENDERER_VERSION}, seed {self.seed}); "
            "not real CrossTask features"
        )
