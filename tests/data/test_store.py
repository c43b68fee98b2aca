import pytest
import torch
from tensordict import TensorDict

from topic_rl.data.h5 import read_maniskill_trajectories
from topic_rl.data.store import DemoCacheError, load_demos, save_demos


def _demo(n=6):
    return TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2),
                       "episode": torch.tensor([0, 0, 0, 1, 1, 1][:n])}, batch_size=[n])


def test_roundtrip(tmp_path):
    td = _demo()
    save_demos(td, tmp_path / "e", {"task": "x"})
    back = load_demos(tmp_path / "e")
    assert (back.to_tensordict() == td).all()


def test_interrupted_write_is_not_valid(tmp_path):
    entry = tmp_path / "e"
    save_demos(_demo(), entry, {"task": "x"})
    (entry / "topic_rl_demos.json").unlink()  # as if killed before the manifest landed
    with pytest.raises(DemoCacheError, match=f"{entry}: no complete demo entry"):
        load_demos(entry)


def test_truncated_memmap_is_detected(tmp_path):
    entry = tmp_path / "e"
    save_demos(_demo(), entry, {"task": "x"})
    data = next(p for p in (entry / "td").rglob("observation.memmap"))
    data.write_bytes(data.read_bytes()[:10])
    with pytest.raises(DemoCacheError, match=str(entry)):
        load_demos(entry).to_tensordict()


def test_corrupt_h5_gives_clear_error(tmp_path):
    h5 = tmp_path / "demos.h5"
    h5.write_bytes(b"\x89HDF\r\n\x1a\n" + b"garbage" * 100)
    (tmp_path / "demos.json").write_text('{"episodes": [{"episode_id": 0}]}')
    with pytest.raises(DemoCacheError, match=f"{h5}: cannot read ManiSkill trajectories"):
        read_maniskill_trajectories(h5)


def test_truncated_real_h5(tmp_path):
    import h5py
    import numpy as np

    h5 = tmp_path / "real.h5"
    with h5py.File(h5, "w") as f:
        g = f.create_group("traj_0")
        g["actions"] = np.zeros((4, 2), np.float32)
        g.create_group("obs")["x"] = np.zeros((5, 3), np.float32)
    (tmp_path / "real.json").write_text('{"episodes": [{"episode_id": 0, "episode_seed": 0}]}')
    assert read_maniskill_trajectories(h5)[0][1].batch_size == torch.Size([4])
    h5.write_bytes(h5.read_bytes()[:1000])
    with pytest.raises(DemoCacheError, match=str(h5)):
        read_maniskill_trajectories(h5)


def test_missing_json(tmp_path):
    h5 = tmp_path / "x.h5"
    h5.write_bytes(b"")
    with pytest.raises(DemoCacheError, match="x.json: missing"):
        read_maniskill_trajectories(h5)
