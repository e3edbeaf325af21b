"""The learning models: they can learn, checkpoints round trip, bad checkpoints are refused."""

from __future__ import annotations

import struct
import zipfile

import pytest
import torch

from shared.model import (
    CNP,
    FFNN,
    Checkpoint,
    CheckpointError,
    CNPConfig,
    FFNNConfig,
    Normaliser,
    gaussian_nll,
    load_checkpoint,
    save_checkpoint,
)


def _tiny_cnp_task(generator: torch.Generator, batch: int = 16):
    """Functions y = a sin(3 u) + b, one (a, b) per batch row: a CNP must read them from context."""
    a = torch.rand(batch, 1, 1, generator=generator) * 2 - 1
    b = torch.rand(batch, 1, 1, generator=generator) - 0.5
    u = torch.rand(batch, 20, 1, generator=generator) * 2 - 1
    return u, a * torch.sin(3 * u) + b


def test_cnp_learns_from_context():
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    model = CNP(CNPConfig(in_dim=1, out_dim=1, hidden=(64, 64), latent=64))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for step in range(700):
        u, y = _tiny_cnp_task(generator)
        mean, sigma = model(u[:, :10], y[:, :10], u[:, 10:])
        loss = gaussian_nll(mean, sigma, y[:, 10:])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        first = first if first is not None else loss.item()
    u, y = _tiny_cnp_task(torch.Generator().manual_seed(99), batch=64)
    with torch.no_grad():
        mean, _ = model(u[:, :10], y[:, :10], u[:, 10:])
    error = (mean - y[:, 10:]).abs().mean().item()
    spread = (y[:, 10:] - y[:, 10:].mean()).abs().mean().item()
    assert loss.item() < first - 1.0
    assert error < 0.35 * spread


def test_ffnn_overfits_a_tiny_dataset():
    torch.manual_seed(0)
    u = torch.linspace(-1, 1, 32).unsqueeze(-1)
    y = torch.cat([u ** 2, torch.sin(3 * u)], dim=-1)
    model = FFNN(FFNNConfig(in_dim=1, out_dim=2, hidden=(64, 64, 64, 64)))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(600):
        loss = torch.nn.functional.mse_loss(model(u), y)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < 1e-3


def _checkpoint() -> Checkpoint:
    torch.manual_seed(1)
    model = CNP(CNPConfig(in_dim=3, out_dim=2, hidden=(16, 16), latent=8))
    normaliser = Normaliser.fit(torch.randn(50, 3) * 4 + 1, torch.randn(50, 2))
    return Checkpoint(role="global", model=model, normaliser=normaliser, meta={"seed": 1, "data": "x.npz"})


def test_checkpoint_round_trips_with_normalisation(tmp_path):
    original = _checkpoint()
    path = tmp_path / "global.pt"
    save_checkpoint(path, original)
    loaded = load_checkpoint(path, role="global", kind="cnp")
    assert loaded.model.config == original.model.config
    assert loaded.normaliser == original.normaliser and loaded.meta == original.meta
    u, y, q = torch.randn(2, 5, 3), torch.randn(2, 5, 2), torch.randn(2, 4, 3)
    with torch.no_grad():
        for a, b in zip(original.model(u, y, q), loaded.model(u, y, q)):
            assert torch.equal(a, b)
    assert torch.allclose(loaded.normaliser.y_back(loaded.normaliser.y(y)), y, atol=1e-5)
    assert not list(tmp_path.glob("*.tmp"))


def _largest_tensor_bytes(path) -> tuple[int, int]:
    """File offset and size of the largest tensor's stored bytes in a torch checkpoint (a zip), so a
    test corrupts weights rather than whatever happens to sit in the middle of the file."""
    with zipfile.ZipFile(path) as archive:
        info = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    header = path.read_bytes()[info.header_offset:info.header_offset + 30]
    name_length, extra_length = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_length + extra_length, info.file_size


def test_bad_checkpoints_give_clear_errors(tmp_path):
    path = tmp_path / "global.pt"
    save_checkpoint(path, _checkpoint())
    with pytest.raises(CheckpointError, match="expected 'local'"):
        load_checkpoint(path, role="local")
    with pytest.raises(CheckpointError, match="model kind"):
        load_checkpoint(path, kind="ffnn")
    corrupt = tmp_path / "corrupt.pt"
    data = bytearray(path.read_bytes())
    start, size = _largest_tensor_bytes(path)
    data[start + size // 2: start + size // 2 + 64] = b"\xff" * 64
    corrupt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        load_checkpoint(corrupt)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(truncated)
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["encoder.0.weight"][0, 0] += 1.0
    tampered = tmp_path / "tampered.pt"
    torch.save(payload, tampered)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(tampered)
    payload = torch.load(path, weights_only=True)
    payload["config"]["latent"] = 32
    mismatched = tmp_path / "mismatched.pt"
    torch.save(payload, mismatched)
    with pytest.raises(CheckpointError, match="do not match the config"):
        load_checkpoint(mismatched)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "none.pt")
