"""Faults: checkpoint writes that fail (ENOSPC), corrupt/truncated checkpoints, resume from the
newest valid one, an unwritable run directory and non-finite losses."""

from __future__ import annotations

import errno
import logging
import os
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader, TensorDataset

from nrio.training import checkpoint_io
from nrio.training.checkpoint_io import (
    AtomicCheckpointIO,
    CorruptCheckpointError,
    atomic_write_bytes,
    load_checkpoint,
    newest_valid_checkpoint,
)
from nrio.training.guards import NonFiniteGuard


class _Tiny(L.LightningModule):
    """A linear regression; ``nan_steps`` are global steps whose loss is made NaN."""

    def __init__(self, nan_steps=(), guard: NonFiniteGuard | None = None):
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)
        self.nan_steps = set(nan_steps)
        self.guard = guard
        self.seen: list[tuple[int, torch.Tensor]] = []

    def training_step(self, batch, batch_idx):
        x, y = batch
        loss = ((self.lin(x) - y) ** 2).mean()
        if self.global_step in self.nan_steps:
            loss = loss * float("nan")
        self.seen.append((self.global_step, self.lin.weight.detach().clone()))
        if self.guard is not None and not self.guard.check(loss, self.global_step):
            return None
        return loss

    def validation_step(self, batch, batch_idx):
        x, y = batch
        self.log("val_loss", ((self.lin(x) - y) ** 2).mean())

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _loader(n=8):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 2, generator=g)
    return DataLoader(TensorDataset(x, x.sum(-1, keepdim=True)), batch_size=2)


def _trainer(tmp_path, epochs=2, **kw):
    return L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        plugins=[AtomicCheckpointIO()],
        callbacks=[
            ModelCheckpoint(
                dirpath=tmp_path / "checkpoints",
                filename="best",
                monitor="val_loss",
                save_last=True,
                save_top_k=1,
            )
        ],
        **kw,
    )


def _fit(tmp_path, epochs=2, ckpt_path=None, module=None):
    module = module or _Tiny()
    trainer = _trainer(tmp_path, epochs)
    trainer.fit(module, _loader(), _loader(4), ckpt_path=ckpt_path)
    return trainer, module


# ------------------------------------------------------------------------ atomic saves
def test_trainer_keeps_the_last_two_checkpoints(tmp_path):
    _fit(tmp_path, epochs=2)
    d = tmp_path / "checkpoints"
    last, prev = load_checkpoint(d / "last.ckpt"), load_checkpoint(d / "last.ckpt.prev")
    assert (last["epoch"], prev["epoch"]) == (1, 0)
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp")]


def test_enospc_during_save_keeps_the_previous_checkpoint(tmp_path, full_disk):
    _fit(tmp_path, epochs=1)
    last = tmp_path / "checkpoints" / "last.ckpt"
    before = last.read_bytes()
    full_disk(checkpoint_io)
    with pytest.raises(OSError) as e:
        AtomicCheckpointIO().save_checkpoint({"state_dict": {}, "epoch": 9}, last)
    assert e.value.errno == errno.ENOSPC
    assert last.read_bytes() == before and load_checkpoint(last)["epoch"] == 0
    assert not [p for p in last.parent.iterdir() if p.name.endswith(".tmp")]


def test_atomic_write_replaces_and_keeps_previous(tmp_path):
    p = tmp_path / "f.bin"
    atomic_write_bytes(p, b"one", keep_previous=True)
    atomic_write_bytes(p, b"two", keep_previous=True)
    atomic_write_bytes(p, b"three", keep_previous=True)
    assert p.read_bytes() == b"three" and (tmp_path / "f.bin.prev").read_bytes() == b"two"


def test_unserialisable_checkpoint_never_touches_the_disk(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    p = folder / "last.ckpt"
    p.write_bytes(b"old")
    with pytest.raises(Exception):  # noqa: B017 - whatever pickle raises
        AtomicCheckpointIO().save_checkpoint({"state_dict": {}, "f": lambda: 0}, p)
    assert p.read_bytes() == b"old" and sorted(x.name for x in folder.iterdir()) == ["last.ckpt"]


# ---------------------------------------------------------------- corrupt checkpoints
def _truncate(p: Path, keep: float = 0.5) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage", "not_a_checkpoint"])
def test_corrupt_checkpoint_error_names_the_file(tmp_path, damage):
    _fit(tmp_path, epochs=1)
    p = tmp_path / "checkpoints" / "last.ckpt"
    if damage == "truncate":
        _truncate(p)
    elif damage == "empty":
        p.write_bytes(b"")
    elif damage == "garbage":
        p.write_bytes(b"\x00not a zip" * 100)
    else:
        torch.save({"weights": torch.zeros(2)}, p)
    with pytest.raises(CorruptCheckpointError) as e:
        load_checkpoint(p)
    assert str(p) in str(e.value) and "corrupt or truncated" in str(e.value)


def test_fit_with_an_explicit_corrupt_checkpoint_fails_clearly(tmp_path):
    _fit(tmp_path, epochs=1)
    p = tmp_path / "checkpoints" / "last.ckpt"
    _truncate(p)
    with pytest.raises(CorruptCheckpointError, match="last.ckpt"):
        _fit(tmp_path / "again", epochs=2, ckpt_path=p)


def test_resume_picks_the_newest_valid_checkpoint(tmp_path, caplog):
    _fit(tmp_path, epochs=2)
    d = tmp_path / "checkpoints"
    assert newest_valid_checkpoint(d) == d / "last.ckpt"
    _truncate(d / "last.ckpt")  # killed mid-copy by something outside our writer
    now = time.time()
    os.utime(d / "last.ckpt", (now + 10, now + 10))  # and it is the newest file
    with caplog.at_level(logging.WARNING, logger="nrio.checkpoint"):
        chosen = newest_valid_checkpoint(d)
    assert chosen is not None and chosen.name in ("last.ckpt.prev", "best.ckpt", "best.ckpt.prev")
    assert "last.ckpt" in caplog.text and "skipping" in caplog.text
    trainer, _ = _fit(tmp_path / "resumed", epochs=3, ckpt_path=chosen)
    assert trainer.current_epoch == 3


def test_no_valid_checkpoint_gives_none(tmp_path):
    assert newest_valid_checkpoint(tmp_path / "missing") is None
    (tmp_path / "last.ckpt").write_bytes(b"")
    (tmp_path / "best.ckpt").write_bytes(b"PK\x03\x04broken")
    assert newest_valid_checkpoint(tmp_path) is None


def test_missing_checkpoint_is_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        load_checkpoint(tmp_path / "nope.ckpt")


# ------------------------------------------------------------------------ run directory
def test_unwritable_run_dir_fails_at_start(tmp_path, monkeypatch):
    from nrio.cli.train import _check_writable

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        _check_writable(blocker / "run")  # parent is a file: nothing can be created
    real = Path.write_text

    def read_only(self, *a, **k):
        if self.name == ".write_test":
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(Path, "write_text", read_only)
    with pytest.raises(OSError, match="not writable"):
        _check_writable(tmp_path / "run")


# ------------------------------------------------------------------------ non-finite loss
def test_guard_skips_then_aborts():
    g = NonFiniteGuard(max_consecutive=3)
    assert g.check(torch.tensor(1.0), 0)
    assert not g.check(torch.tensor(float("nan")), 1)
    assert not g.check(float("inf"), 2)
    assert g.check(0.5, 3) and g.consecutive == 0 and g.skipped == 2
    assert not g.check(float("nan"), 4) and not g.check(float("nan"), 5)
    with pytest.raises(FloatingPointError, match="3 steps in a row"):
        g.check(float("nan"), 6)
    with pytest.raises(ValueError):
        NonFiniteGuard(0)


def test_guard_in_training_skips_the_step_without_touching_weights(tmp_path):
    module = _Tiny(nan_steps={1}, guard=NonFiniteGuard(3))
    trainer = _trainer(tmp_path, epochs=1)
    trainer.fit(module, _loader())
    steps = [s for s, _ in module.seen]
    assert steps == [0, 1, 2, 3]  # 4 batches; the NaN one is the second
    weights = [w for _, w in module.seen]
    assert not torch.equal(weights[1], weights[0])  # a normal step moves the weights
    torch.testing.assert_close(weights[2], weights[1], rtol=0, atol=0)  # the NaN step did not
    assert module.guard.skipped == 1 and torch.isfinite(module.lin.weight).all()


def test_guard_in_training_aborts_after_consecutive_nans(tmp_path):
    module = _Tiny(nan_steps=set(range(100)), guard=NonFiniteGuard(3))
    with pytest.raises(FloatingPointError, match="in a row"):
        _trainer(tmp_path, epochs=1).fit(module, _loader())


class _Payload:
    """An object whose unpickling would run code (here: create a file)."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_a_checkpoint_carrying_code_is_refused_not_run(tmp_path):
    from nrio.localizer import load_model
    from nrio.training.checkpoint_io import UnsafeCheckpointError

    marker = tmp_path / "payload_ran"
    p = tmp_path / "shared.ckpt"
    torch.save({"state_dict": {}, "nrio": {"model": {}}, "extra": _Payload(str(marker))}, p)
    with pytest.raises(UnsafeCheckpointError) as e:
        load_checkpoint(p)
    assert str(p) in str(e.value) and "refused to load" in str(e.value)
    with pytest.raises(ValueError, match="refused to load"):
        load_model(p)  # the Localizer's and nrio-predict's loader
    assert not marker.exists()  # nothing of the payload ran
    # the same file through a loader that trusts it would run the payload
    torch.load(p, weights_only=False)
    assert marker.exists()
