"""The batched beam planner: DDN's Algorithm 1 as a TorchRL ``MPCPlannerBase`` over the latent env.

Each of the ``T`` steps expands every beam of every query at once: P (the proposal) scores the next
action of all ``[B, n]`` beams in one call, each beam keeps its ``k`` best (or ``k`` sampled) actions,
T steps the ``[B, n, k]`` candidates in one call, the candidates are ranked by the plan score of
:mod:`ddn_rl.planners.search` (``-||x - x_g||²``, optionally ``+ λ Σ log P``; the ablations: ``Σ log P``
without T, distance over all actions without P) and the ``η`` best of each query survive. Back-pointers
recover the best plan, its predicted states and the top plans. The only Python loops are over the
horizon and over blocks of ``chunk_size`` queries (to bound memory and stay in cache: a block holds
``chunk_size · η · k`` candidate states); nothing loops over single queries or beams. On CPU the
blocks are searched by ``workers`` threads side by side (one intra-op thread each), which on a few
cores beats splitting each op of one block over them.

The outputs and the MPC behaviour (``forward`` returns the first action of a plan over the steps
left, so ``env.rollout(policy=planner)`` is receding-horizon MPC) are those of
:class:`~ddn_rl.planners.base.LatentMPCPlanner`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from ddn_rl.envs import LatentPlanningEnv
    >>> from ddn_rl.modules import DDNConfig, DualDynamicsNetwork
    >>> ddn = DualDynamicsNetwork(16, 6, DDNConfig(latent_dim=8, hidden_dim=8, prior_hidden=8))
    >>> env = LatentPlanningEnv(ddn, horizon=3)
    >>> planner = BeamPlanner(env, beam_width=4)  # or BeamPlanner.from_model(ddn, 3, beam_width=4)
    >>> td = TensorDict({"observation": torch.randn(5, 16), "goal_observation": torch.randn(5, 16)}, [5])
    >>> out = planner.plan(td)
    >>> out["plan"].shape, out["plan_states"].shape, out["plans"].shape, out["plan_score"].shape
    (torch.Size([5, 3]), torch.Size([5, 4, 8]), torch.Size([5, 4, 3]), torch.Size([5]))
    >>> bool((out["plans"][:, 0] == out["plan"]).all())
    True
    >>> rollout = env.rollout(3, planner, tensordict=env.reset(td), auto_reset=False)  # MPC in the env
    >>> rollout["action"].shape
    torch.Size([5, 3])
"""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

from ddn_rl.modules.dynamics import ScratchMemory
from ddn_rl.planners.base import LatentMPCPlanner, intra_op_threads
from ddn_rl.planners.search import PlanningInputError, SearchStart, positive_int

__all__ = ["BeamPlanner", "CPU_CHUNK_SIZE", "CUDA_CHUNK_SIZE", "CPU_MAX_CANDIDATES", "CUDA_MAX_CANDIDATES", "KEPT_SCRATCH_BYTES"]

#: queries per block on CPU: 16-64 measured alike on a 2-core Xeon (benchmarks/plan.py), 32 best
CPU_CHUNK_SIZE = 32
#: queries per block on CUDA (about 200 MB of candidate states per block at η = k = 20, L = 128)
CUDA_CHUNK_SIZE = 1024
#: children a block may hold on CPU (η · k each query): bounds the scratch memory (about 1.5 KB a child at
#: L = 128), so wide beams search fewer queries per block (beam 80: 2) instead of growing it
CPU_MAX_CANDIDATES = 16_384
#: the same on CUDA (a block of 1,024 queries at η = k = 20 holds 409,600)
CUDA_MAX_CANDIDATES = 1 << 19
#: scratch memory a planner keeps between the searches of one thread, at most (bytes): a single query's
#: candidate buffers (about 0.4 MB at η = k = 20, L = 128) are then not allocated and paged in on every call
#: (measured 0.18 ms of a 1.9 ms search here); a larger batch's are freed after its search
KEPT_SCRATCH_BYTES = 4 << 20


class BeamPlanner(LatentMPCPlanner):
    """Batched beam search in DDN's latent space (Algorithm 1), usable as a TorchRL MPC policy.

    Args:
        env: a :class:`~ddn_rl.envs.LatentPlanningEnv` (``action_mode="categorical"``, ``batch_size=()``):
            the model planned with is ``env.ddn`` (its ablation configs work too), the plan length ``T``
            is ``env.horizon``. :meth:`from_model` builds one for a model.
        beam_width: ``η``, beams kept per query after each step (paper: 20).
        expand_k: actions each beam expands (default ``η``; capped at ``A``; ``no_p`` expands all).
        prior_weight: ``λ`` in ``-||x - x_g||² + λ Σ log P`` (default 0, the paper's ranking).
        expansion: ``"topk"`` (P's most likely actions) or ``"sample"`` (drawn from P, no repeats).
        mode: ``"ddn"``, ``"no_t"`` or ``"no_p"`` (default: what the model has), see
            :mod:`ddn_rl.planners.search`.
        score: ``"distance"`` (the paper's) or ``"likelihood"`` (the plan's log-likelihood under DDN,
            with T's calibrated goal variance), see :mod:`ddn_rl.planners.search`.
        goal_term: ``"every"`` or ``"final"``: the likelihood score's goal term on partial plans.
        chunk_size: queries searched together; ``None``: all at once; ``"auto"`` (default):
            :data:`CPU_CHUNK_SIZE` on CPU (measured best here, in cache), :data:`CUDA_CHUNK_SIZE`
            on CUDA (enough work per kernel; not measured: no GPU was available).
        max_candidates: the most children a block holds (``η · k`` per query), which bounds the scratch
            memory; blocks are cut to fit (at least one query). ``"auto"`` (default):
            :data:`CPU_MAX_CANDIDATES` on CPU, :data:`CUDA_MAX_CANDIDATES` on CUDA; ``None``: no bound.
        workers: CPU threads that search blocks of queries side by side, each with one intra-op
            thread (default: ``torch.get_num_threads()``; 1 = one block after the other, with
            torch's intra-op threads). Batches of at least ``2 · workers`` queries are cut so that every
            worker gets a block; a search that is one block runs on one intra-op thread. Not used on CUDA.
        action_key: where ``forward`` writes the action.
    """

    def __init__(
        self,
        env,
        beam_width: int = 20,
        expand_k: int | None = None,
        prior_weight: float = 0.0,
        expansion: str = "topk",
        mode: str | None = None,
        score: str = "distance",
        goal_term: str = "every",
        chunk_size: int | str | None = "auto",
        max_candidates: int | str | None = "auto",
        workers: int | None = None,
        action_key="action",
    ):
        super().__init__(env, beam_width, expand_k, prior_weight, expansion, mode, score, goal_term, action_key)
        self.chunk_size = self._size_or_auto("chunk_size", chunk_size)
        self.max_candidates = self._size_or_auto("max_candidates", max_candidates)
        self.workers = None if workers is None else positive_int("workers", workers)
        self._kept_scratch: dict[int, ScratchMemory] = {}  # thread id -> its small scratch memory (KEPT_SCRATCH_BYTES)

    @staticmethod
    def _size_or_auto(name: str, value):
        if value is None or value == "auto":
            return value
        try:
            return positive_int(name, value)
        except PlanningInputError:
            raise PlanningInputError(f'{name} must be an integer >= 1, "auto" or None, got {value!r}') from None

    def block_size(self, device: torch.device, queries: int) -> int:
        """Queries per block: ``chunk_size``, cut so that a block holds at most ``max_candidates`` children."""
        cuda = device.type == "cuda"
        step = self.chunk_size
        if step == "auto":
            step = CUDA_CHUNK_SIZE if cuda else CPU_CHUNK_SIZE
        step = max(queries, 1) if step is None else step
        cap = self.max_candidates
        if cap == "auto":
            cap = CUDA_MAX_CANDIDATES if cuda else CPU_MAX_CANDIDATES
        if cap is not None:
            step = min(step, max(1, cap // (self.beam_width * self.num_expanded)))
        return step

    def _workers(self) -> int:
        return self.workers if self.workers is not None else torch.get_num_threads()

    def _blocks(self, device: torch.device, queries: int) -> int:
        """Queries per block: :meth:`block_size`, cut so that every CPU worker gets a block (of at least 2 queries)."""
        step = self.block_size(device, queries)
        workers = self._workers()
        if device.type == "cpu" and workers > 1 and queries >= 2 * workers:
            step = min(step, -(-queries // workers))
        return step

    def _plan_threads(self, queries: int) -> int | None:
        """One intra-op thread for a search that is one CPU block (with ``workers`` other than 1).

        Its ops are small: splitting them over threads gains little, and on a shared machine a 2-thread
        op waits for a descheduled thread (measured: one query in 380 ms with 2 threads, 3 ms with 1).
        """
        device = self.search.device
        if device.type != "cpu" or self.workers == 1 or queries > self._blocks(device, queries):
            return None
        return 1

    def _search(self, start: SearchStart, horizon: int) -> dict:
        n = start.state.shape[0]
        step = self._blocks(start.state.device, n)
        thread = threading.get_ident()  # one search at a time per thread: its kept scratch is its own
        scratch = self._kept_scratch.pop(thread, None) or ScratchMemory()
        ctx = dataclasses.replace(self.search.context(), scratch=scratch)
        blocks = [
            SearchStart(
                start.state[i : i + step],
                start.goal[i : i + step],
                start.prev_action[i : i + step],
                None if start.hidden is None else start.hidden[i : i + step],
                start.batch_shape,
            )
            for i in range(0, n, step)
        ]
        if self.expansion == "sample" and self.search.uses_prior:
            # each block draws from its own generator, seeded in block order from torch's: reproducible
            # under torch.manual_seed whichever thread searches which block when
            device = start.state.device
            for block, seed in zip(blocks, torch.randint(2**62, (len(blocks),)).tolist()):
                block.generator = torch.Generator(device).manual_seed(seed)
        workers = self._workers()
        if len(blocks) > 1 and workers > 1 and start.state.device.type == "cpu":
            parts = self._search_blocks_in_threads(ctx, blocks, horizon, min(workers, len(blocks)))
        else:
            parts = [self._search_block(ctx, block, horizon) for block in blocks]
        if scratch.nbytes <= KEPT_SCRATCH_BYTES:
            self._kept_scratch[thread] = scratch
        if len(parts) == 1:
            return parts[0]
        return {k: None if parts[0][k] is None else torch.cat([p[k] for p in parts]) for k in parts[0]}

    def _search_blocks_in_threads(self, ctx, blocks: list, horizon: int, workers: int) -> list:
        """Search the blocks on ``workers`` threads with one intra-op thread each.

        Blocks are independent, so this gives the same results as the sequential loop; on a few CPU
        cores it is faster (and less hurt by other processes) than splitting every op of one block
        over the cores. torch's intra-op threads are 1 for the call (:func:`~ddn_rl.planners.base.intra_op_threads`).
        """
        local = threading.local()
        grad = torch.is_grad_enabled()

        def run(block):
            own = getattr(local, "ctx", None)
            if own is None:  # the tables are shared, the scratch memory is per thread
                own = local.ctx = dataclasses.replace(ctx, scratch=ScratchMemory())
                # torch sets a new thread's OpenMP / MKL thread count lazily, at its first parallel op: set it
                # before the first matmul, whose rounding depends on it (else the thread's first block can
                # differ in the last bit from the same block searched elsewhere)
                torch.set_num_threads(1)
            with torch.set_grad_enabled(grad):
                return self._search_block(own, block, horizon)

        with intra_op_threads(1), ThreadPoolExecutor(max_workers=workers, thread_name_prefix="beam-planner") as pool:
            return list(pool.map(run, blocks))

    def _search_block(self, ctx, start: SearchStart, horizon: int) -> dict:
        # Indices into a step's children or beams are flat over the block's queries (LatentSearch.select), so
        # every gather is one take / index_select; a single query (the interactive case) builds no index at all.
        search = self.search
        q, latent = start.state.shape
        k = self.num_expanded
        device, dtype = start.state.device, start.state.dtype
        goal = start.goal[:, None]  # [q, 1, L]
        state = start.state[:, None]  # the beams: [q, n, L]
        prev = start.prev_action[:, None]
        hidden = None if start.hidden is None else start.hidden[:, None]
        cum = torch.zeros(q, 1, device=device, dtype=dtype)  # Σ log P of each beam
        parents, actions, states = [], [], []  # per step [q, width]: flat index of the parent beam, action, state
        root_hidden = None
        goal_gates = search.goal_gates(ctx, goal)
        goal_offset = search.goal_offset(ctx, goal[:, :, None])
        for t in range(horizon):
            log_prior, next_hidden = search.log_prior(ctx, state, prev, goal, hidden, goal_gates)
            if t == 0 and next_hidden is not None:
                root_hidden = next_hidden[:, 0]
            cand_actions, cand_log_prior = search.candidates(log_prior, k, self.expansion, start.generator)  # [q, n, k]
            cand_cum = cum.unsqueeze(-1) + cand_log_prior
            width = min(self.beam_width, cand_actions.shape[1] * cand_actions.shape[2])
            best, index, state = search.select(
                ctx, state, cand_actions, goal, cand_cum, search.distance_weight(t, horizon), width, goal_offset
            )  # best first; index flat over the block's q · n · k children
            parent = torch.div(index, cand_actions.shape[-1], rounding_mode="floor")  # flat over the q · n beams
            prev = cand_actions.take(index)
            cum = cand_cum.take(index)
            if next_hidden is not None:  # one parent (the root): its state broadcasts over the children
                if next_hidden.shape[1] == 1:
                    hidden = next_hidden
                else:
                    hidden = next_hidden.reshape(-1, *next_hidden.shape[2:]).index_select(0, parent.view(-1))
                    hidden = hidden.view(q, width, *next_hidden.shape[2:])
            parents.append(parent)
            actions.append(prev)
            states.append(state)
        # back-track every final beam (and the states of the best one): `beam` indexes the flat beams of step t
        columns, best_states = [actions[-1]], [states[-1][:, 0]]
        beam = parents[-1]
        for t in range(horizon - 2, -1, -1):
            columns.append(actions[t].take(beam))
            best_states.append(states[t].reshape(-1, latent).index_select(0, beam[:, 0]))
            beam = parents[t].take(beam)
        best_states.append(start.state)
        return {
            "plans": torch.stack(columns[::-1], dim=-1),
            "plan_states": torch.stack(best_states[::-1], dim=1),
            "plans_score": best,
            "plans_log_prob": cum,
            "root_hidden": root_hidden,
        }
