"""Reading checkpoints without torch (shared.checkpoint_file) against torch's own loader."""

from __future__ import annotations

import pickle
import subprocess
import sys
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.checkpoint_file import CheckpointData, CheckpointError, NormStats, linears, read_checkpoint
from shared.model import CNP, Checkpoint, CNPConfig, Normaliser, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(ROOT.glob("services/*/weights/*.pt"))


def _same_as_torch(path: Path) -> None:
    """The reader against ``torch.load`` itself (``load_checkpoint`` reads through the reader), and
    the network ``load_checkpoint`` builds from it holds the same weights."""
    data, payload = read_checkpoint(path), torch.load(path, map_location="cpu", weights_only=True)
    assert (data.role, data.kind) == (payload["role"], payload["kind"])
    assert data.config == payload["config"]
    assert asdict(data.normaliser) == payload["normaliser"]
    assert data.meta == payload["meta"]
    state = payload["state_dict"]
    assert sorted(data.arrays) == sorted(state)
    for name, tensor in state.items():
        assert data.arrays[name].dtype == np.float32 and data.arrays[name].shape == tuple(tensor.shape), name
        assert np.array_equal(data.arrays[name], tensor.numpy()), name
    built = load_checkpoint(path).model.state_dict()
    assert all(torch.equal(built[name], tensor) for name, tensor in state.items())


def test_there_are_shipped_checkpoints_to_hold_the_reader_to():
    assert len(SHIPPED) >= 6


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: f"{p.parent.parent.name}/{p.name}")
def test_every_shipped_checkpoint_reads_as_torch_loads_it(path):
    _same_as_torch(path)


def _crowd_checkpoint() -> Checkpoint:
    torch.manual_seed(3)
    config = CNPConfig(in_dim=4, out_dim=2, hidden=(8, 8), latent=6, agent_dim=5, agent_hidden=(7,), agent_latent=3)
    normaliser = Normaliser.fit(torch.randn(40, 4), torch.randn(40, 2))
    return Checkpoint(role="local", model=CNP(config), normaliser=normaliser, meta={"features": ["goal"], "seed": 3})


def test_a_freshly_saved_checkpoint_reads_as_torch_loads_it(tmp_path):
    path = tmp_path / "crowd.pt"
    save_checkpoint(path, _crowd_checkpoint())
    _same_as_torch(path)
    data = read_checkpoint(path, role="local", kind="cnp")
    layers = linears(data, "agents", path, 5, 3)
    assert [w.shape for w, _ in layers] == [(7, 5), (3, 7)] and all(w.dtype == np.float64 for w, _ in layers)


def test_bad_checkpoints_give_clear_errors_without_torch(tmp_path):
    path = tmp_path / "crowd.pt"
    save_checkpoint(path, _crowd_checkpoint())
    with pytest.raises(CheckpointError, match="expected 'global'"):
        read_checkpoint(path, role="global")
    with pytest.raises(CheckpointError, match="model kind 'cnp', expected ffnn"):
        read_checkpoint(path, kind="ffnn")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        read_checkpoint(tmp_path / "none.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(truncated)
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["encoder.0.weight"][0, 0] += 1.0
    tampered = tmp_path / "tampered.pt"
    torch.save(payload, tampered)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        read_checkpoint(tampered)
    payload = torch.load(path, weights_only=True)
    payload["normaliser"]["u_std"] = payload["normaliser"]["u_std"][:2]
    short = tmp_path / "short.pt"
    torch.save(payload, short)
    with pytest.raises(CheckpointError, match="normaliser.u_std has the wrong length"):
        read_checkpoint(short)
    payload = torch.load(path, weights_only=True)
    payload["config"]["latent"] = 32
    mismatched = tmp_path / "mismatched.pt"
    torch.save(payload, mismatched)
    data = read_checkpoint(mismatched)
    with pytest.raises(CheckpointError, match=r"state_dict\.encoder\.4\.weight gives 6 outputs, the config needs 32"):
        linears(data, "encoder", mismatched, 6, data.config["latent"])


class _Planted:
    """Unpickling this would run a shell command (what a crafted file tries)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os
        return os.system, (f"touch {self.marker}",)


def test_a_crafted_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    crafted = tmp_path / "crafted.pt"
    with zipfile.ZipFile(crafted, "w") as archive:
        archive.writestr("crafted/data.pkl", pickle.dumps({"checkpoint_version": _Planted(marker)}, protocol=2))
        archive.writestr("crafted/byteorder", "little")
    with pytest.raises(CheckpointError, match="not a readable checkpoint \\(UnpicklingError\\)"):
        read_checkpoint(crafted)
    assert not marker.exists()


def test_layers_whose_shapes_do_not_chain_are_named():
    arrays = {"net.0.weight": np.zeros((4, 3), np.float32), "net.0.bias": np.zeros(4, np.float32),
              "net.2.weight": np.zeros((2, 5), np.float32), "net.2.bias": np.zeros(2, np.float32)}
    data = CheckpointData("local", "ffnn", {"in_dim": 3, "out_dim": 2}, NormStats([0] * 3, [1] * 3, [0] * 2, [1] * 2),
                          {}, arrays)
    with pytest.raises(CheckpointError, match=r"state_dict\.net\.2\.weight takes 5 inputs, the layer before gives 4"):
        linears(data, "net", "x.pt")
    with pytest.raises(CheckpointError, match="no layers under 'decoder'"):
        linears(data, "decoder", "x.pt")
    arrays.pop("net.2.bias")
    with pytest.raises(CheckpointError, match=r"state_dict\.net\.2: weight \(2, 5\) and bias None"):
        linears(data, "net", "x.pt")


def test_the_crowd_navigators_local_planner_runs_without_torch():
    """``cnp``'s local planner (both path CNPs, ``vo``, the guard) and the FFNN baseline read their
    weights without torch; ``cnp-local`` loads it to encode its stored context."""
    code = ("import sys\n"
            "from services.local_planner import registry\n"
            "registry.make('cnp-switch-fallback'); registry.make('ffnn-local')\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "registry.make('cnp-local')\n"
            "assert 'torch' in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          check=False)
    assert done.returncode == 0, done.stderr[-2000:]


def test_a_payload_of_plain_data_reads_back(tmp_path):
    """Scalars, nested lists and tuples in meta survive the restricted unpickler unchanged."""
    checkpoint = _crowd_checkpoint()
    checkpoint.meta = {"nested": [1, [2.5, "x"], {"k": (1, 2)}], "flag": True, "none": None}
    path = tmp_path / "meta.pt"
    save_checkpoint(path, checkpoint)
    assert read_checkpoint(path).meta == checkpoint.meta
