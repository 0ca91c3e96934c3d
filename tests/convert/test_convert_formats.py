"""Weight-file reading and writing (o2a_jax.convert.formats): bit-exact round trips, containers,
the DDP prefix, low-precision casts, and the torch-extra error when torch is absent."""

import datetime
import sys

import ml_dtypes
import numpy as np
import pytest
from helpers.reference_paths import FIXTURE_DIR

from o2a_jax.convert import formats

FIXTURE = FIXTURE_DIR / "state_dict.npz"
try:
    import torch
except ImportError:  # .[dev] (CI) includes torch; a bare install has no torch
    torch = None


@pytest.fixture(scope="module")
def fixture_sd():
    with np.load(FIXTURE) as npz:
        return {k: npz[k] for k in npz.files}


def _assert_identical(a, b, *, ordered=True):
    assert (list(a) if ordered else sorted(a)) == (list(b) if ordered else sorted(b))
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        assert a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


def test_fixture_has_the_documented_entries(fixture_sd):
    # 869 entries, 9 int64 num_batches_tracked scalars: the README's numbers.
    assert len(fixture_sd) == 869
    ints = [k for k, v in fixture_sd.items() if v.dtype == np.int64]
    assert len(ints) == 9 and all(fixture_sd[k].shape == () for k in ints)


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_round_trip_is_bit_exact(tmp_path, fixture_sd, suffix):
    path = tmp_path / f"w{suffix}"
    formats.save_state_dict(path, fixture_sd)
    # .npz keeps the state-dict order; safetensors stores its own order.
    _assert_identical(formats.load_state_dict(path), fixture_sd, ordered=suffix == ".npz")


def test_ddp_prefix_is_stripped_only_when_every_key_has_it(tmp_path):
    sd = {"module.a.weight": np.ones(2, np.float32), "module.b": np.zeros(1, np.float32)}
    path = tmp_path / "ddp.safetensors"
    formats.save_state_dict(path, sd)
    assert list(formats.load_state_dict(path)) == ["a.weight", "b"]
    assert list(formats.load_state_dict(path, strip_ddp=False)) == list(sd)
    mixed = {"module.a": np.ones(1, np.float32), "b": np.ones(1, np.float32)}
    assert list(formats.strip_ddp_prefix(mixed)) == ["module.a", "b"]


def test_low_precision_is_cast_to_float32_exactly_on_request(tmp_path):
    # bfloat16 bit patterns chosen by hand; their float32 value is the pattern shifted left by 16.
    bits = np.array([0x3F80, 0xC049, 0x0001, 0x7F7F, 0x3EAB], np.uint16)
    bf16 = bits.view(ml_dtypes.bfloat16)
    expected_bf = (bits.astype(np.uint32) << 16).view(np.float32)
    f16 = np.array([1.0, -2.5, 6.103515625e-05, 65504.0, 0.333251953125], np.float16)
    sd = {"bf": bf16, "h": f16, "i": np.array(7, np.int64), "f": np.float32([0.1])}
    path = tmp_path / "lp.safetensors"
    formats.save_state_dict(path, sd)

    kept = formats.load_state_dict(path)
    assert kept["bf"].dtype == ml_dtypes.bfloat16 and kept["h"].dtype == np.float16

    cast = formats.load_state_dict(path, to_float32=True)
    assert cast["bf"].dtype == np.float32 and cast["h"].dtype == np.float32
    np.testing.assert_array_equal(cast["bf"], expected_bf)
    np.testing.assert_array_equal(cast["h"], np.array([1.0, -2.5, 2.0**-14, 65504.0, 1365 / 4096]))
    assert cast["i"].dtype == np.int64 and cast["f"].dtype == np.float32


def test_containers_are_unwrapped_and_ambiguity_raises():
    sd = {"w": np.ones(1)}
    assert formats.unwrap_state_dict({"model": sd, "optimizer": {}, "epoch": 3}) is sd
    assert formats.unwrap_state_dict({"state_dict": sd, "global_step": 10}) is sd
    assert formats.unwrap_state_dict({"state_dict": {"model": sd}}) is sd
    assert formats.unwrap_state_dict(sd) is sd
    with pytest.raises(ValueError, match="ambiguous"):
        formats.unwrap_state_dict({"model": sd, "state_dict": sd})
    with pytest.raises(ValueError, match="mapping"):
        formats.unwrap_state_dict([sd])


def test_bad_paths_and_values_raise(tmp_path):
    with pytest.raises(ValueError, match="suffix"):
        formats.load_state_dict(tmp_path / "w.bin")
    with pytest.raises(FileNotFoundError):
        formats.load_state_dict(tmp_path / "absent.safetensors")
    with pytest.raises(ValueError, match="numpy arrays"):
        formats.save_state_dict(tmp_path / "w.npz", {"a": [1.0]})


def test_missing_torch_raises_the_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` raise ImportError
    with pytest.raises(formats.TorchNotInstalledError, match=r'pip install -e "\.\[torch\]"'):
        formats.save_state_dict(tmp_path / "w.ckpt", {"a": np.ones(1, np.float32)})
    (tmp_path / "x.pth").write_bytes(b"not read")
    with pytest.raises(ImportError, match="torch"):
        formats.load_state_dict(tmp_path / "x.pth")


def test_ckpt_round_trip_with_torch_or_install_hint_without(tmp_path, fixture_sd):
    """With torch: an official-style {"model": {"module." + key: tensor}} file reads back
    bit-exact, bfloat16 included. Without torch (a bare install): the clear error."""
    sd = dict(fixture_sd)
    sd["extra.bf16"] = np.array([0x3F80, 0xC049], np.uint16).view(ml_dtypes.bfloat16)
    path = tmp_path / "one2any.ckpt"
    if torch is None:
        with pytest.raises(formats.TorchNotInstalledError, match=r"\.\[torch\]"):
            formats.save_state_dict(path, sd)
        return
    tensors = {"module." + k: torch.from_numpy(v.copy()) for k, v in fixture_sd.items()}
    tensors["module.extra.bf16"] = torch.tensor([1.0, -3.140625], dtype=torch.bfloat16)
    torch.save({"model": tensors, "epoch": 5}, path)
    _assert_identical(formats.load_state_dict(path), sd)

    unsafe = tmp_path / "callbacks.ckpt"  # arbitrary objects are refused, not unpickled
    torch.save({"state_dict": tensors, "callbacks": {"t": datetime.date(2022, 8, 1)}}, unsafe)
    with pytest.raises(ValueError, match="other than tensors"):
        formats.load_state_dict(unsafe)

    out = tmp_path / "written.pth"
    formats.save_state_dict(out, sd)
    raw = torch.load(out, weights_only=True)
    assert list(raw) == ["model"] and raw["model"]["extra.bf16"].dtype == torch.bfloat16
    _assert_identical(formats.load_state_dict(out), sd)
