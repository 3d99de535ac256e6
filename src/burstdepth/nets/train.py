"""Training of the residual-flow network: pre-training, then fine-tuning for bracketed input.

Stage 1 (pre-training) shows the network pairs with one shared photometric
jitter, Adam (0.9, 0.999), learning rate 1e-4 dropping to 1e-5 (the paper's
step schedule) after a linear warm-up that the paper does not have: without
it Adam's first steps switch off most ReLUs of the 16-channel layer (the
network collapses to a zero residual, the minimiser of the EPE while its
features are still uninformative) and learning stalls. Stage 2 (fine-tuning)
draws jitter, exposure and noise independently for reference and target, at
1e-5 (:mod:`.data`). The loss is the average end-point error (EPE) of the
residual flow, in pixels.

On CPUs with AMX it trains in bfloat16 autocast with channels-last memory. With
two threads, any other busy process on the two cores stalls every OpenMP
barrier: use ``threads=1`` on a shared machine (speeds: docs/training.md,
docs/findings.md).

Everything is a pure function of the configuration: batch ``step`` is drawn from
the random stream (seed, step), so an interrupted run resumed from its last
checkpoint continues exactly as if it had never stopped.

Files in the output folder:
    log.csv                        step, stage, lr, train_epe, val_epe, val_epe_bracketed,
                                   val_initial_epe, seconds (EPEs in pixels; val_* only on
                                   validation rows; seconds of training since the start)
    checkpoint-NNNNNNN.pt          model, optimiser, step, configuration; the newest two kept
    residual_flow_pretrained.pt    weights after stage 1 (the "without fine-tuning" ablation)
    residual_flow.pt               weights after stage 2: the file to ship
"""

import csv
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..progress import Progress
from .data import (
    FINETUNE,
    PRETRAIN,
    DataConfig,
    FlowBatch,
    training_generator,
    training_rng,
    validation_set,
)
from .loading import WeightsError, read_weights, save_weights
from .model import PAPER_PARAMETER_COUNT, ResidualFlowNet, bfloat16_is_fast, stack_input

PRETRAINED_WEIGHTS = "residual_flow_pretrained.pt"
FINAL_WEIGHTS = "residual_flow.pt"
LOG_FILE = "log.csv"
LOG_COLUMNS = ("step", "stage", "lr", "train_epe", "val_epe", "val_epe_bracketed", "val_initial_epe", "seconds")
_CHECKPOINT_PATTERN = "checkpoint-*.pt"
_EPE_EPSILON = 1e-6  # px^2 under the square root of the loss, so that its gradient exists at zero error
_PROGRESS_INTERVAL_S = 0.5
_SPEED_FIELDS = ("threads",)  # a run may resume with other values of these
_REMOVED_FIELDS = {"pyramid_levels": 1}  # settings since removed, at the value that training now always has


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run. Steps are optimiser steps (one batch each)."""

    data: DataConfig = field(default_factory=DataConfig)  # crop size and augmentation
    batch_size: int = 8  # pairs per step
    pretrain_steps: int = 27_000  # stage 1
    finetune_steps: int = 9_000  # stage 2
    warmup_steps: int = 1000  # stage 1 learning rate rises linearly from 0 over these steps ...
    lr: float = 1e-4  # ... to this ...
    lr_decayed: float = 1e-5  # ... after the fraction decay_at of stage 1
    decay_at: float = 0.7  # fraction of stage 1
    lr_finetune: float = 1e-5  # stage 2 learning rate
    seed: int = 0  # initial weights and training data
    init_weights: str | None = None  # start from these weights instead of random ones (e.g. to fine-tune further)
    input_normalisation: str | None = None  # of the images (model.normalise_input); None: "per_image", or
    # the init_weights' own
    validation_seed: int = 2018  # the fixed held-out set (its own textures, never trained on)
    validation_pairs: int = 64  # pairs in each held-out set (constant exposure, bracketed)
    threads: int = 2  # torch CPU threads (use 1 when other processes share the cores)
    bfloat16: bool = True  # autocast to bfloat16 where that is fast (AMX CPUs, bf16 GPUs)
    log_every: int = 50  # steps per row of log.csv
    validate_every: int = 1000  # steps per validation (a multiple of log_every)
    checkpoint_every: int = 500  # steps per checkpoint (a multiple of log_every)

    def __post_init__(self) -> None:
        if self.validate_every % self.log_every or self.checkpoint_every % self.log_every:
            raise ValueError("validate_every and checkpoint_every must be multiples of log_every")
        if min(self.batch_size, self.finetune_steps, self.warmup_steps, self.log_every,
               self.threads, self.validation_pairs) < 1 or self.pretrain_steps < 0:
            raise ValueError("batch size, fine-tuning steps, warm-up, log interval, threads and validation pairs "
                             "must be positive, pre-training steps at least 0")
        if min(self.lr, self.lr_decayed, self.lr_finetune) <= 0:
            raise ValueError("learning rates must be positive")
        if self.pretrain_steps == 0 and self.init_weights is None:
            raise ValueError("without pre-training steps, give init_weights to fine-tune")

    @classmethod
    def smoke(cls) -> "TrainConfig":
        """A few steps on tiny crops, for tests (seconds)."""
        data = DataConfig(crop=32, n_textures=4, texture_size=64)
        return cls(data=data, batch_size=2, pretrain_steps=3, finetune_steps=2, warmup_steps=2, validation_pairs=2,
                   threads=1, log_every=1, validate_every=2, checkpoint_every=2)

    @property
    def total_steps(self) -> int:
        return self.pretrain_steps + self.finetune_steps

    def stage_at(self, step: int) -> str:
        """PRETRAIN or FINETUNE: the stage of the step that follows ``step`` completed steps."""
        return PRETRAIN if step < self.pretrain_steps else FINETUNE

    def lr_at(self, step: int) -> float:
        """Learning rate of the step that follows ``step`` completed steps."""
        if step >= self.pretrain_steps:
            return self.lr_finetune
        if step >= self.decay_at * self.pretrain_steps:
            return self.lr_decayed
        return self.lr * min(1.0, (step + 1) / self.warmup_steps)


def end_point_error(flow: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Average end-point error, pixels: mean over B, H, W of |flow - reference| (2-vectors).

    Args:
        flow, reference: (B, 2, H, W) float32, pixels.

    Returns:
        A scalar tensor, differentiable (a 1e-6 px^2 floor keeps the gradient finite at zero).
    """
    return ((flow - reference) ** 2).sum(dim=1).add(_EPE_EPSILON).sqrt().mean()


class _Batches:
    """FlowBatch -> network tensors on one device."""

    def __init__(self, device: torch.device):
        self.device = device
        self.memory_format = torch.channels_last if device.type == "cpu" else torch.contiguous_format

    def tensor(self, array: np.ndarray) -> torch.Tensor:
        """(B, H, W, C) numpy -> (B, C, H, W) float32 on the device."""
        return torch.from_numpy(array).to(self.device).permute(0, 3, 1, 2).contiguous()

    def tensors(self, batch: FlowBatch) -> tuple[torch.Tensor, ...]:
        """(reference, target, initial flow, true flow), (B, C, H, W) each."""
        return tuple(self.tensor(array) for array in (batch.reference, batch.target, batch.initial_flow, batch.flow))


class _Progress:
    """Training progress on one line (progress.Progress), rewritten at most every half second."""

    def __init__(self, total: int, start: int, enabled: bool):
        self.line = Progress("training", total, quiet=not enabled)
        self.total, self.start = total, start
        self.started = time.perf_counter()
        self.shown = 0.0

    def update(self, done: int, stage: str, train_epe: float, val_epe: float, final: bool = False) -> None:
        now = time.perf_counter()
        if not final and now - self.shown < _PROGRESS_INTERVAL_S:
            return
        self.shown = now
        rate = (done - self.start) / max(now - self.started, 1e-9)
        eta_s = (self.total - done) / rate if rate > 0 else float("inf")
        eta = f"{eta_s / 60:.0f} min" if np.isfinite(eta_s) else "?"
        val = f", validation EPE {val_epe:.3f} px" if np.isfinite(val_epe) else ""
        self.line.update(done, f"{stage}, train EPE {train_epe:.3f} px{val}, {rate:.1f} steps/s, ETA {eta}")
        if final:
            self.line.close()


def _checkpoints(out_dir: Path) -> list[Path]:
    """Checkpoint files of a folder, oldest first."""
    return sorted(out_dir.glob(_CHECKPOINT_PATTERN))


def _save_checkpoint(out_dir: Path, net: ResidualFlowNet, optimiser: torch.optim.Optimizer, step: int,
                     config: TrainConfig, seconds: float) -> None:
    """Write checkpoint-<step>.pt atomically and keep the newest two."""
    path = out_dir / f"checkpoint-{step:07d}.pt"
    temporary = path.with_name(path.name + ".part")
    torch.save({"model": net.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                "config": dataclasses.asdict(config), "seconds": seconds}, temporary)
    temporary.replace(path)
    for old in _checkpoints(out_dir)[:-2]:
        old.unlink()


def _results_config(config: dict) -> dict:
    """A configuration (as a dict) without the fields that change speed only, nor removed ones at the value that
    training now always has (so that an earlier run's checkpoint of the same training resumes)."""
    removed = {name for name, value in config.items() if name in _REMOVED_FIELDS and value == _REMOVED_FIELDS[name]}
    return {name: value for name, value in config.items() if name not in _SPEED_FIELDS and name not in removed}


def _load_checkpoint(path: Path, config: TrainConfig) -> dict:
    """A checkpoint's contents, checked against the configuration of the run that resumes it."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # malformed bytes raise UnpicklingError, EOFError, RuntimeError, IndexError ...
        raise WeightsError(f"the training checkpoint {path} is unreadable ({error}); delete it to go back to "
                           "the previous checkpoint, or pass resume=False to start again") from error
    if _results_config(checkpoint.get("config", {})) != _results_config(dataclasses.asdict(config)):
        raise WeightsError(f"{path.parent} holds a training run with another configuration; use another "
                           "output folder, or pass resume=False to start again there")
    return checkpoint


class _Log:
    """log.csv: one row per log interval; rows after the resumed checkpoint are dropped."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        kept = []
        if resume_step is not None and path.is_file():
            with path.open(newline="") as file:
                kept = [row for row in csv.DictReader(file) if int(row["step"]) <= resume_step]
        with path.open("w", newline="") as file:
            writer = csv.DictWriter(file, LOG_COLUMNS)
            writer.writeheader()
            writer.writerows(kept)

    def write(self, row: dict) -> None:
        with self.path.open("a", newline="") as file:
            csv.DictWriter(file, LOG_COLUMNS).writerow(row)


def _validate(net: ResidualFlowNet, sets: dict[str, tuple[torch.Tensor, ...]], chunk: int, autocast: bool,
              device: torch.device) -> dict[str, float]:
    """Mean EPE of the refined flow on each held-out set (reference, target, initial flow, true flow), pixels."""
    net.eval()
    errors = {}
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
        for name, (reference, target, initial, truth) in sets.items():
            total = 0.0
            for start in range(0, truth.shape[0], chunk):
                part = slice(start, start + chunk)
                residual = net(stack_input(reference[part], target[part], initial[part]))
                refined = initial[part] + residual.to(initial.device, initial.dtype)
                total += float(torch.linalg.vector_norm(refined - truth[part], dim=1).sum())
            errors[name] = total / truth[:, 0].numel()
    net.train()
    return errors


def _loss(net: ResidualFlowNet, batch: tuple[torch.Tensor, ...], memory_format: torch.memory_format,
          autocast: bool, device: torch.device) -> torch.Tensor:
    """The training loss: the EPE of the residual flow for a batch (reference, target, initial flow, true flow)."""
    reference, target, initial, truth = batch
    x = stack_input(reference, target, initial).contiguous(memory_format=memory_format)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
        prediction = net(x).float()
    return end_point_error(prediction, truth - initial)


def train(config: TrainConfig, out_dir: Path, resume: bool = True, progress: bool = True) -> Path:
    """Pre-train and fine-tune the residual-flow network; write weights, checkpoints and a log.

    Args:
        config: the run's settings.
        out_dir: output folder (created); see the module docstring for its files.
        resume: continue from the newest checkpoint in ``out_dir`` if there is one
            (it must come from the same configuration); if False, start again and
            overwrite.
        progress: print a progress line on stderr.

    Returns:
        The path of the final weights, ``out_dir / "residual_flow.pt"``.

    Raises:
        WeightsError: a checkpoint to resume is unreadable or from another configuration.

    Uses CUDA when available, else the CPU with ``config.threads`` threads
    (restored afterwards) and bfloat16 autocast on AMX CPUs.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    autocast = config.bfloat16 and (bfloat16_is_fast(device)
                                    or (device.type == "cuda" and torch.cuda.is_bf16_supported()))
    threads_before = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(config, out_dir, resume, progress, device, autocast)
    finally:
        torch.set_num_threads(threads_before)


def _train(config: TrainConfig, out_dir: Path, resume: bool, progress: bool, device: torch.device,
           autocast: bool) -> Path:
    batches = _Batches(device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        net = ResidualFlowNet(config.input_normalisation or "per_image")
    if config.init_weights is not None:
        net = read_weights(Path(config.init_weights))[0]
        if config.input_normalisation not in (None, net.input_normalisation):
            raise WeightsError(f"{config.init_weights} was trained with the {net.input_normalisation!r} input "
                               f"normalisation, this run asks for {config.input_normalisation!r}")
    net = net.to(device, memory_format=batches.memory_format)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.lr, betas=(0.9, 0.999))

    existing = _checkpoints(out_dir)
    start, seconds_before = 0, 0.0
    if resume and existing:
        checkpoint = _load_checkpoint(existing[-1], config)
        net.load_state_dict(checkpoint["model"])
        optimiser.load_state_dict(checkpoint["optimiser"])
        start, seconds_before = checkpoint["step"], checkpoint["seconds"]
    else:
        for old in existing:
            old.unlink()
    log = _Log(out_dir / LOG_FILE, start if resume and existing else None)
    final_path = out_dir / FINAL_WEIGHTS
    if start == config.total_steps:
        return final_path

    generator = training_generator(config.data, config.seed)
    held_out = {name: validation_set(config.data, config.validation_seed, config.validation_pairs, mode)
                for name, mode in (("val_epe", PRETRAIN), ("val_epe_bracketed", FINETUNE))}
    initial_epe = held_out["val_epe"].initial_epe  # the same geometry, hence initial flow, in both sets
    validation = {name: batches.tensors(pairs) for name, pairs in held_out.items()}

    bar = _Progress(config.total_steps, start, progress)
    started = time.perf_counter()
    running_sum, running_count, last_val = 0.0, 0, float("nan")
    net.train()
    for step in range(start, config.total_steps):
        stage, lr = config.stage_at(step), config.lr_at(step)
        for group in optimiser.param_groups:
            group["lr"] = lr
        batch = generator.batch(training_rng(config.seed, step), config.batch_size, stage)
        loss = _loss(net, batches.tensors(batch), batches.memory_format, autocast, device)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

        done = step + 1
        running_sum, running_count = running_sum + loss.item(), running_count + 1
        stage_end = done in (config.pretrain_steps, config.total_steps)
        seconds = seconds_before + time.perf_counter() - started
        if done % config.log_every == 0 or stage_end:
            row = {"step": done, "stage": stage, "lr": lr, "train_epe": running_sum / running_count,
                   "seconds": round(seconds, 1)}
            if done % config.validate_every == 0 or stage_end:
                errors = _validate(net, validation, 2 * config.batch_size, autocast, device)
                row.update(errors, val_initial_epe=initial_epe)
                last_val = errors["val_epe"]
            log.write(row)
        bar.update(done, stage, running_sum / running_count, last_val, final=done == config.total_steps)
        if done % config.log_every == 0 or stage_end:
            running_sum, running_count = 0.0, 0
        if stage_end:
            metadata = {"stage": stage, "steps": done, "parameters": PAPER_PARAMETER_COUNT,
                        "val_epe": row["val_epe"], "val_epe_bracketed": row["val_epe_bracketed"],
                        "val_initial_epe": initial_epe, "config": dataclasses.asdict(config)}
            name = PRETRAINED_WEIGHTS if stage == PRETRAIN else FINAL_WEIGHTS
            save_weights(net, out_dir / name, metadata)
        if done % config.checkpoint_every == 0 or stage_end:
            _save_checkpoint(out_dir, net, optimiser, done, config, seconds)
    return final_path
