"""Planning with an unknown horizon: test windows of every length in ``[t_min, t_max]``, planned without their length.

Each system is trained once (on ``train_horizon``-step windows, model selection on that horizon's
validation split; or, with ``train_horizons: [3, 4, 5, 6]``, on the windows of every one of those lengths,
one length per batch in proportion to their windows, selected on the validation windows of the same
lengths: :class:`~ddn_rl.data.mixed_horizon.MixedHorizonWindows`) or loaded from ``checkpoints``;
retrieval is indexed once per length. The rules ``learned_stop`` (a stop head on a DDN's P) and
``length_head`` (a classifier of the length from start and goal, shared by every system) fit their
head on the training windows of every length planned, selected on the validation windows of those lengths. Every test window
of every length (the test split curated at each horizon: windows of several lengths of the same
videos) is then planned for **every** length of the range, and each of the system's length rules
(``rules.<system>``, docs/variable_horizon.md) picks one:

- DDN: ``likelihood`` (Σ log P + log N(x_g; x̂_T, σ²_T), σ²_T calibrated per length on validation
  windows), ``likelihood+prior`` (plus the log of the training split's share of each length), ``epsilon``
  (the shortest plan whose predicted end is within ε of the goal, ε chosen on validation windows),
  ``epsilon_relative`` (the same with the distance over σ²_T);
- DDN w/o T: ``log_prob`` (Σ log P), ``log_prob+prior``;
- retrieval: ``nearest`` (the nearest training window over the indexes of every length);
- any DDN with P: ``learned_stop`` (Σ log P + log p(length = T) of a learned end token); any system:
  ``length_head`` (the most likely length from the start and goal observations).

Every system also gets the **known-length** row (each window planned with its true length, from the same
search): the reference. The table has the length accuracy, the mean length error and SR / mAcc / mIoU over
the mixed windows (a plan of the wrong length fails SR; mAcc is over the true steps, the missing ones
wrong; mIoU compares the sets), each with a 90 % bootstrap interval over test videos; the run directory
gets ``tables.md`` and ``results.json`` (last, atomically).

    python recipes/variable_horizon.py                                   # DDN, w/o T, retrieval; T in 3..6
    python recipes/variable_horizon.py variable_horizon=quick             # a fifth of the videos, few epochs
    python recipes/variable_horizon.py 'checkpoints={ddn: outputs/train/ddn-T3/<run>/checkpoints/best.pt}'
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from pathlib import Path

# spinning OpenMP waits stall every parallel op when another process holds a core (docs/training.md)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ddn_rl.utils.config import config_mapping  # noqa: E402
from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("variable_horizon")

#: the table's columns
COLUMNS = ("length_accuracy", "length_error", "success_rate", "mean_accuracy", "miou")
LABELS = {"length_accuracy": "length acc", "length_error": "length error (steps)"}
#: systems indexed once per length instead of trained
PER_LENGTH = ("retrieval",)
RULE_LABELS = {"known": "known T (reference)", "likelihood": "likelihood", "likelihood+prior": "likelihood + length prior",
               "epsilon": "ε-stop", "epsilon_relative": "ε-stop, relative to σ²_T", "log_prob": "Σ log P", "log_prob+prior": "Σ log P + length prior", "nearest": "nearest window",
               "learned_stop": "learned stop (Σ log P + log p(stop))", "length_head": "length head"}
#: the options of each head's fit (ddn_rl/training/length_heads.py)
HEAD_OPTIONS = ("epochs", "lr", "batch_size", "hidden")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "variable_horizon.yaml"


def _integer(cfg: DictConfig, key: str, low: int) -> int:
    value = cfg.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{key}: must be an integer >= {low}, got {value!r}")
    return int(value)


def check_options(cfg: DictConfig) -> dict:
    """The recipe's options, each bad one refused with a line naming its key; returns them checked."""
    from ddn_rl.pipeline import check_system_names
    from ddn_rl.planners.horizon import PlanningInputError, parse_rule
    from ddn_rl.utils.recipe import check_recipe_config, check_run_options

    check_recipe_config(cfg, CONFIG_FILE)
    t_min, t_max = _integer(cfg, "t_min", 1), _integer(cfg, "t_max", 1)
    if t_min > t_max:
        raise ValueError(f"t_min: {t_min} is greater than t_max {t_max}; the lengths are t_min … t_max")
    if t_min == t_max:
        raise ValueError(f"t_min = t_max = {t_min}: one length is the known horizon; give a range (e.g. t_min=3 t_max=6)")
    train_horizon = _integer(cfg, "train_horizon", 1)
    train_horizons = None
    if cfg.get("train_horizons") is not None:
        from ddn_rl.data.mixed_horizon import check_train_horizons

        listed = OmegaConf.to_container(cfg.train_horizons, resolve=True) if OmegaConf.is_config(cfg.train_horizons) else cfg.train_horizons
        train_horizons = list(check_train_horizons(listed))
        if len(train_horizons) < 2:
            raise ValueError(f"train_horizons: {train_horizons} is one horizon; use train_horizon={train_horizons[0]} (or list several)")
    for head in ("stop_head", "length_head"):
        options = config_mapping(cfg, head, "{epochs, lr, batch_size, hidden}")
        unknown = sorted(set(options) - set(HEAD_OPTIONS))
        if unknown:
            raise ValueError(f"{head}: unknown keys {unknown}; expected {list(HEAD_OPTIONS)}")
        for key, value in options.items():  # checked again where the head is fitted, after the systems are trained
            if key == "lr" and not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
                raise ValueError(f"{head}.lr: must be a finite number > 0, got {value!r}")
            if key != "lr" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{head}.{key}: must be an integer >= 1, got {value!r}")
    systems = list(cfg.systems or [])
    if not systems or len(set(systems)) != len(systems):
        raise ValueError(f"systems: expected a non-empty list of distinct system names, got {systems}")
    check_system_names(systems, "systems")
    rules = config_mapping(cfg, "rules", "{system: [rule, ...]}")  # the rules of systems not listed are not used
    for name, listed in rules.items():
        if not isinstance(listed, list):
            raise ValueError(f"rules.{name}: expected a list of length rules, got {listed!r}")
        for rule in listed:
            try:
                parse_rule(rule)
            except PlanningInputError as err:
                raise ValueError(f"rules.{name}: {err}") from None
    checkpoints = config_mapping(cfg, "checkpoints", "{system: path}")
    for name, path in checkpoints.items():
        if name not in systems:
            raise ValueError(f"checkpoints.{name}: not in systems {systems}")
        if name in PER_LENGTH:
            raise ValueError(f"checkpoints.{name}: {name} is indexed once per length on the training split; it takes no checkpoint")
        if not isinstance(path, str) or not path:
            raise ValueError(f"checkpoints.{name}: expected one checkpoint path (one model plans every length), got {path!r}")
    check_run_options(cfg, {"eval_batch_size": 1, "batch_size": 1, "n_resamples": 1})
    return {"lengths": list(range(t_min, t_max + 1)), "train_horizon": train_horizon, "train_horizons": train_horizons, "systems": systems,
            "rules": {name: list(rules.get(name) or []) for name in systems}, "checkpoints": checkpoints}


def model_config(cfg: DictConfig, name: str) -> dict:
    """``ddn_rl/conf/model/<name>.yaml`` with ``model_overrides.<name>``; seeded samplers get the run's seed."""
    from compare import SEEDED_SAMPLERS  # recipes/compare.py, next to this script

    from ddn_rl.pipeline import model_config as read_model_config

    overrides = config_mapping(cfg, "model_overrides", "{system: {key: value}}")
    merged = read_model_config(name, overrides.get(name) or {})
    if name in SEEDED_SAMPLERS:
        merged["seed"] = int(cfg.seed)
    return merged


def build_systems(cfg: DictConfig, opts: dict, splits: dict, run_dir: Path, device) -> tuple[dict, dict]:
    """``({name: system or {T: system}}, {name: record})``: trained at ``train_horizon``, loaded, or indexed per length."""
    from ddn_rl.pipeline import train_or_load
    from ddn_rl.systems import build_system
    from ddn_rl.training.checkpoint import dataset_digest, load_checkpoint, load_system

    optim = OmegaConf.to_container(cfg.optim, resolve=True)
    systems, records = {}, {}
    for name in opts["systems"]:
        t0 = time.perf_counter()
        config = model_config(cfg, name)
        if name in PER_LENGTH:
            per_length = {}
            for t in opts["lengths"]:
                train = splits[t]["train"]
                system = build_system(name, train.obs_dim, train.num_actions, t, config).to(device)
                system.fit(train)
                per_length[t] = system
            systems[name] = per_length
            records[name] = {"system": name, "trained_on": "indexed once per length", "train_s": time.perf_counter() - t0}
            continue
        path = opts["checkpoints"].get(name)
        if path is not None:
            path = hydra.utils.to_absolute_path(path)
            payload = load_checkpoint(path, map_location=device)
            system = load_system(path, map_location=device, payload=payload)
            if system.system_name != name:
                raise ValueError(f"checkpoints.{name}: {path} holds a {system.system_name} system, not {name}")
            if "train" not in splits.get(system.horizon, {}):  # trained on a horizon outside the lengths
                splits[system.horizon] = {**splits.get(system.horizon, {}), **load_splits(cfg, system.horizon, ("train",))}
            own = splits[system.horizon]["train"]
            digest = dataset_digest(own)
            if payload.get("data_digest") not in (None, digest) and not str(payload.get("data_digest")).startswith("mixed-"):
                raise ValueError(f"checkpoints.{name}: {path} was trained on data {payload['data_digest']}, but these data.* options "
                                 f"curate {digest} at T={system.horizon}; pass the options it was trained on (e.g. data.features)")
            system.fit(own)  # non-gradient state (e.g. observation statistics), where a system has some
            record = {"system": name, "checkpoint": path, "data_digest": payload.get("data_digest"),
                      "trained_on": f"{system.horizon}-step windows (the checkpoint)"}
        elif opts["train_horizons"] is not None:
            horizons = opts["train_horizons"]
            mixed = mixed_splits(cfg, splits, horizons)
            system, record = train_or_load(name, config, optim, mixed, horizons[-1], run_dir / "runs" / name, seed=int(cfg.seed),
                                           device=device, progress=bool(cfg.progress))
            record["trained_on"] = f"windows of {horizons[0]}–{horizons[-1]} steps ({mixed['train'].windows_per_horizon})"
        else:
            h = opts["train_horizon"]
            if "val" not in splits.get(h, {}):  # a training horizon outside the lengths
                splits[h] = {**splits.get(h, {}), **load_splits(cfg, h, ("train", "val"))}
            system, record = train_or_load(name, config, optim, splits[h], h, run_dir / "runs" / name, seed=int(cfg.seed), device=device,
                                           progress=bool(cfg.progress))
            record["trained_on"] = f"{h}-step windows"
        if hasattr(system, "reset"):
            system.reset()
        record["train_s"] = time.perf_counter() - t0
        record["model_horizon"] = int(system.horizon)
        systems[name], records[name] = system, record
    return systems, records


def mixed_splits(cfg: DictConfig, splits: dict, horizons) -> dict:
    """``{"train", "val"}``: the windows of every horizon of ``horizons`` as :class:`MixedHorizonWindows`
    (splits of horizons outside the lengths curated and loaded here)."""
    from ddn_rl.data.mixed_horizon import MixedHorizonWindows

    for h in horizons:
        if "val" not in splits.get(h, {}) or "train" not in splits.get(h, {}):
            splits[h] = {**splits.get(h, {}), **load_splits(cfg, h, ("train", "val"))}
    return {split: MixedHorizonWindows({h: splits[h][split] for h in horizons}, batch_size=int(cfg.batch_size)) for split in ("train", "val")}


def fit_heads(cfg: DictConfig, opts: dict, systems: dict, splits: dict, device) -> tuple[dict, object, dict]:
    """``({name: StopHead}, LengthHead or None, {head: record})``: the heads the rules need, fitted on the
    training windows of every length planned and selected on their validation windows."""
    from ddn_rl.training.length_heads import fit_length_head, fit_stop_head

    rules = opts["rules"]
    need_stop = [name for name in opts["systems"] if "learned_stop" in rules[name]]
    need_length = any("length_head" in rules[name] for name in opts["systems"])
    if not need_stop and not need_length:
        return {}, None, {}
    mixed = mixed_splits(cfg, splits, opts["lengths"])
    stop_heads, records = {}, {}
    for name in need_stop:
        system = systems[name]
        ddn = getattr(system, "ddn", None) if not isinstance(system, dict) else None
        if ddn is None or ddn.conjugate_dynamics is None:
            raise ValueError(f"rules.{name}: learned_stop reads a stop from a DDN's action prior P; {name} has none")
        t0 = time.perf_counter()
        stop_heads[name], record = fit_stop_head(ddn, mixed["train"], mixed["val"], seed=int(cfg.seed),
                                                 **config_mapping(cfg, "stop_head", "{epochs, lr, batch_size, hidden}"))
        records[f"stop_head/{name}"] = {**record, "fit_s": time.perf_counter() - t0}
        log.info("%s: stop head, best epoch %d, validation NLL %.4f", name, record["best_epoch"], record["val_loss"])
    length_head = None
    if need_length:
        t0 = time.perf_counter()
        length_head, record = fit_length_head(mixed["train"], mixed["val"], seed=int(cfg.seed), device=device,
                                              **config_mapping(cfg, "length_head", "{epochs, lr, batch_size, hidden}"))
        records["length_head"] = {**record, "fit_s": time.perf_counter() - t0}
        log.info("length head: best epoch %d, validation accuracy %.4f", record["best_epoch"], record["val_accuracy"])
    return stop_heads, length_head, records


def load_splits(cfg: DictConfig, horizon: int, which) -> dict:
    from ddn_rl.pipeline import make_splits

    root = cfg.data.get("cache_root")
    return make_splits(cfg.data, horizon, int(cfg.batch_size), cache_root=hydra.utils.to_absolute_path(root) if root else None,
                       progress=bool(cfg.progress), splits=tuple(which))


def has_dynamics(system) -> bool:
    ddn = getattr(system, "ddn", None)
    return ddn is not None and ddn.forward_dynamics is not None


def calibrate(system, name: str, rules: list, splits: dict, lengths: list, cfg: DictConfig, device, log_prior, heads=None) -> dict:
    """What a DDN with T needs from validation: σ²_r per length, ε of each stopping rule, and each rule's
    validation length accuracy."""
    import torch

    from ddn_rl.evaluation.variable_horizon import choose_plans, collect_length_candidates
    from ddn_rl.planners.calibration import calibrate_goal_variance, calibrate_stop_epsilon
    from ddn_rl.planners.horizon import STOP_RULES, stop_distance

    if not has_dynamics(system):
        return {"goal_variances": None, "epsilon": {}}
    variances = {t: calibrate_goal_variance(system.ddn, splits[t]["val"].iter_windows(int(cfg.eval_batch_size)), store=False)
                 for t in lengths}
    out = {"goal_variances": variances, "epsilon": {}, "val_length_accuracy": {}}
    if rules:
        val = collect_length_candidates(system, {t: splits[t]["val"] for t in lengths}, int(cfg.eval_batch_size), device, variances,
                                        **(heads or {}))
        true_index = torch.as_tensor(val.gt_length - lengths[0])
        for rule in rules:
            if rule in STOP_RULES:
                out["epsilon"][rule], _ = calibrate_stop_epsilon(stop_distance(val.candidates, rule, variances), true_index)
            _, chosen = choose_plans(val, rule, goal_variances=variances, epsilon=out["epsilon"].get(rule), log_prior=log_prior)
            out["val_length_accuracy"][rule] = float((chosen == val.gt_length).mean())
        log.info("%s: ε %s, validation length accuracy %s", name, out["epsilon"], out["val_length_accuracy"])
    return out


def probe_rules(system, name: str, rules: list, test, lengths: list, log_prior, device, heads=None) -> None:
    """Plan two test windows for every length and apply each rule, so that a rule the system cannot use
    (``likelihood`` without T, ``nearest`` without a plan score) fails before the long passes."""
    import torch

    from ddn_rl.evaluation.variable_horizon import choose_plans, collect_length_candidates
    from ddn_rl.planners.horizon import PlanningInputError

    first = next(iter(test.iter_windows(2)))

    class Two:  # the first two windows of the test split
        def iter_windows(self, batch_size):
            yield first

    probe = collect_length_candidates(system, {int(first["action"].shape[1]): Two()}, 2, device, lengths=lengths, **(heads or {}))
    variances = {t: torch.ones(t) for t in lengths}
    for rule in rules:  # every rule on the probe: ε = 0 for the stopping rules
        try:
            choose_plans(probe, rule, goal_variances=variances, epsilon=0.0, log_prior=log_prior)
        except PlanningInputError as err:
            raise ValueError(f"rules.{name}: {err}") from None


def aggregate_row(result: dict) -> dict:
    m, iv = result["metrics"], result["intervals"]
    return {k: (m[k], *iv[k]) for k in COLUMNS}


def render(results: dict, opts: dict, calibration: dict, diagnostics: dict) -> str:
    from compare import SYSTEM_LABELS

    from ddn_rl.evaluation.report import metrics_table, plain

    rows, by_length, success = {}, {}, {}
    for name, per_rule in results.items():
        for rule, result in per_rule.items():
            label = f"{SYSTEM_LABELS.get(name, name)}: {RULE_LABELS.get(rule, rule)}"
            if rule in calibration[name]["epsilon"]:
                label += f" (ε = {calibration[name]['epsilon'][rule]:.3g})"
            rows[label] = aggregate_row(result)
            by_length[label] = {f"T{t}": v["length_accuracy"] for t, v in result["by_true_length"].items()}
            by_length[label].update({f"chose T{t}": share for t, share in result["chosen_length_share"].items()})
            success[label] = {f"T{t}": v["success_rate"] for t, v in result["by_true_length"].items()}
            success[label].update({f"mAcc T{t}": v["mean_accuracy"] for t, v in result["by_true_length"].items()})
    main = metrics_table(rows, metrics=list(COLUMNS), labels=LABELS, fmt={"length_error": plain})
    lengths = opts["lengths"]
    detail = metrics_table(by_length, metrics=[f"T{t}" for t in lengths] + [f"chose T{t}" for t in lengths],
                           labels={f"T{t}": f"acc, true T={t}" for t in lengths})
    per_length = metrics_table(success, metrics=[f"T{t}" for t in lengths] + [f"mAcc T{t}" for t in lengths],
                               labels={f"T{t}": f"SR, true T={t}" for t in lengths})
    text = (main + "\n\nLength accuracy per true length, and how often each length was chosen (%):\n\n" + detail
            + "\n\nSR and mAcc per true length (%):\n\n" + per_length)
    for name, found in diagnostics.items():
        if found["distance"] is None:
            continue
        cells = {f"true T={t}": {f"T{p}": found["distance"][i][j] for j, p in enumerate(found["lengths"])}
                 for i, t in enumerate(found["lengths"])}
        text += (f"\n\n{SYSTEM_LABELS.get(name, name)}: the predicted end's mean per-dimension squared distance to the goal "
                 "(‖x̂_T − x_g‖² / L) of the best plan of each length (columns), per true length (rows):\n\n"
                 + metrics_table(cells, metrics=[f"T{p}" for p in found["lengths"]], fmt=lambda v: f"{v:.3f}", system_header="windows"))
    return text


def run(cfg: DictConfig) -> Path:
    import torch

    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, describe_protocol
    from ddn_rl.evaluation.report import describe_evaluation, evaluation_note, write_results
    from ddn_rl.evaluation.variable_horizon import KNOWN, choose_plans, collect_length_candidates, evaluate_mixed_lengths, length_diagnostics
    from ddn_rl.planners.horizon import length_log_prior
    from ddn_rl.training.rundir import check_owner
    from ddn_rl.utils.config import ConfigError, build_config
    from ddn_rl.utils.io import atomic_write_text
    from ddn_rl.utils.recipe import make_device

    opts = check_options(cfg)
    lengths = opts["lengths"]
    device = make_device(cfg.device)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    run_dir = Path(os.getcwd())  # hydra.job.chdir: the run directory
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json is never overwritten
    for name in opts["systems"]:
        model_config(cfg, name)  # a missing or bad model config fails before any data are curated
    t_start = time.perf_counter()
    splits = {}
    for t in lengths:
        try:
            splits[t] = load_splits(cfg, t, ("train", "val", "test"))
        except ConfigError as err:  # e.g. no video of the split is that long: say which option asked for the length
            raise ConfigError(f"t_min/t_max: the lengths {lengths[0]}…{lengths[-1]} need {t}-step windows in every split: {err}") from None
    feature_source = splits[lengths[0]]["test"].feature_source
    train_counts = {t: int(splits[t]["train"].num_windows) for t in lengths}
    log_prior = length_log_prior(train_counts, lengths)
    systems, records = build_systems(cfg, opts, splits, run_dir, device)
    stop_heads, length_head, head_records = fit_heads(cfg, opts, systems, splits, device)
    heads = {name: {"stop_head": stop_heads.get(name), "length_head": length_head} for name in opts["systems"]}
    tests = {t: splits[t]["test"] for t in lengths}
    for name in opts["systems"]:
        probe_rules(systems[name], name, opts["rules"][name], tests[lengths[0]], lengths, log_prior, device, heads[name])
    results, calibration, diagnostics = {}, {}, {}
    for name in opts["systems"]:
        system, rules = systems[name], opts["rules"][name]
        t0 = time.perf_counter()
        calibration[name] = calibrate(system, name, rules, splits, lengths, cfg, device, log_prior, heads[name])
        variances = calibration[name]["goal_variances"]
        outcome = collect_length_candidates(system, tests, int(cfg.eval_batch_size), device, variances, **heads[name])
        plan_s = time.perf_counter() - t0
        diagnostics[name] = length_diagnostics(outcome, variances)
        results[name] = {}
        for rule in [KNOWN] + rules:
            plan, chosen = choose_plans(outcome, rule, goal_variances=variances, epsilon=calibration[name]["epsilon"].get(rule),
                                        log_prior=log_prior)
            results[name][rule] = evaluate_mixed_lengths(outcome, plan, chosen, confidence=float(cfg.confidence),
                                                         n_resamples=int(cfg.n_resamples), seed=int(cfg.eval_seed))
            m = results[name][rule]["metrics"]
            print(f"{name:10s} {rule:18s} length acc {100 * m['length_accuracy']:.2f}  SR {100 * m['success_rate']:.2f}  "
                  f"mAcc {100 * m['mean_accuracy']:.2f}  mIoU {100 * m['miou']:.2f}", flush=True)
        records[name]["eval_s"] = time.perf_counter() - t0
        records[name]["plan_s"] = plan_s
    num_windows = {t: int(tests[t].num_windows) for t in lengths}
    mode_share = num_windows[max(train_counts, key=train_counts.get)] / sum(num_windows.values())
    first = next(iter(next(iter(results.values())).values()))
    description = describe_evaluation(describe_protocol(build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)), first["interval"])
    source = f"{feature_source} ({'stand-in renderer, NOT the real CrossTask features' if feature_source.startswith('standin') else 'real'})"
    header = (f"# Planning with an unknown horizon (T = {lengths[0]} … {lengths[-1]})\n\nFeatures: {source}. Seed {int(cfg.seed)}. "
              f"Test windows of every length ({', '.join(f'T={t}: {n}' for t, n in num_windows.items())}), each planned for every "
              "length; a rule picks one (docs/variable_horizon.md). A plan of the wrong length fails SR; mAcc counts the true "
              "steps, the missing ones wrong; mIoU compares the sets of actions. Always choosing the most frequent training "
              f"length would give a length accuracy of {100 * mode_share:.2f} %. Cells: % [{int(round(100 * float(cfg.confidence)))} % "
              f"interval over test videos]. Total time {(time.perf_counter() - t_start) / 60:.1f} min.\n\n" + evaluation_note(description))
    text = atomic_write_text(run_dir / "tables.md", header + "\n\n" + render(results, opts, calibration, diagnostics) + "\n")
    calibrated = {name: {"epsilon": c["epsilon"], "val_length_accuracy": c.get("val_length_accuracy"),
                         "goal_variance": None if c["goal_variances"] is None else {t: v.tolist() for t, v in c["goal_variances"].items()}}
                  for name, c in calibration.items()}
    path = write_results(run_dir / "results.json", {
        "feature_source": feature_source, "evaluation": description, "lengths": lengths, "test_windows": num_windows,
        "train_windows": train_counts, "length_prior": log_prior.exp().tolist(), "most_frequent_length_accuracy": mode_share,
        "results": results, "calibration": calibrated, "diagnostics": diagnostics, "systems": records, "heads": head_records,
        "model_configs": {name: model_config(cfg, name) for name in opts["systems"]}, "config": OmegaConf.to_container(cfg, resolve=True)})
    print("\n" + text.read_text())
    print(f"results: {path}")
    return path


@hydra.main(config_path="../configs", config_name="variable_horizon", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
