"""core/inputs/torch_pickle.py: torch's files and pickled tensors read without torch, against
torch's own loader: dtypes, views, shared storages, both pickle containers; names outside
the allowed set, tensors reaching past their storage and damaged files are refused."""
import io
import pickle
import zipfile

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shert_addon.core.inputs.torch_pickle import RefusedObject, TensorUnpickler, load_torch_zip  # noqa: E402


def tensors():
    base = torch.arange(24, dtype=torch.float64).reshape(4, 6)
    return {"f64": base, "view": base[:, 1::2], "transposed": base.t(), "row": base[2],
            "f32": torch.linspace(-1, 1, 7), "f16": torch.ones(3, dtype=torch.float16),
            "i64": torch.arange(5), "i32": torch.arange(4, dtype=torch.int32), "u8": torch.arange(3, dtype=torch.uint8),
            "bool": torch.tensor([True, False]), "scalar": torch.tensor(2.5), "empty": torch.zeros(0, 3),
            "nested": [torch.eye(2), {"deep": torch.full((2, 2), 7.0)}], "plain": {"a": 1, "b": "text", "c": None}}


def assert_same(ours, theirs):
    if isinstance(theirs, torch.Tensor):
        assert isinstance(ours, np.ndarray) and ours.dtype == theirs.numpy().dtype
        np.testing.assert_array_equal(ours, theirs.numpy())
    elif isinstance(theirs, dict):
        assert set(ours) == set(theirs)
        for k in theirs:
            assert_same(ours[k], theirs[k])
    elif isinstance(theirs, (list, tuple)):
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            assert_same(a, b)
    else:
        assert ours == theirs


def test_torch_save_files_read_as_torch_reads_them(tmp_path):
    data = tensors()
    torch.save(data, tmp_path / "t.pt")
    ours = load_torch_zip(tmp_path / "t.pt")
    assert_same(ours, torch.load(tmp_path / "t.pt", weights_only=True))
    assert ours["view"].flags.c_contiguous and ours["view"].flags.writeable


@pytest.mark.parametrize("protocol", [2, 3, 5])
def test_pickled_tensors_and_np_save_of_tensors(tmp_path, protocol):
    data = tensors()
    assert_same(TensorUnpickler(io.BytesIO(pickle.dumps(data, protocol=protocol))).load(), data)
    np.save(tmp_path / "d.npy", data, allow_pickle=True)  # ECON's parameter files
    with open(tmp_path / "d.npy", "rb") as fh:
        fmt = np.lib.format
        (fmt.read_array_header_1_0 if fmt.read_magic(fh) == (1, 0) else fmt.read_array_header_2_0)(fh)
        assert_same(TensorUnpickler(fh, encoding="latin1").load().item(), data)


class Payload:
    def __reduce__(self):
        return (print, ("pickled code ran",))


def test_other_classes_and_functions_are_refused(tmp_path, capsys):
    torch.save({"state": torch.ones(2), "bad": Payload()}, tmp_path / "bad.pt")
    with pytest.raises(RefusedObject, match="builtins.print"):
        load_torch_zip(tmp_path / "bad.pt")
    with pytest.raises(RefusedObject, match="builtins.print"):
        TensorUnpickler(io.BytesIO(pickle.dumps([Payload()]))).load()
    assert "pickled code ran" not in capsys.readouterr().out
    torch.save(torch.nn.Linear(2, 2), tmp_path / "module.pt")
    with pytest.raises(RefusedObject, match="torch.nn"):  # a whole module is not a state dict
        load_torch_zip(tmp_path / "module.pt")


def _rewrite_pickle(src, dst, edit):
    """Copy the torch.save zip ``src`` to ``dst`` with its data.pkl bytes passed through ``edit``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            zout.writestr(info, edit(data) if info.filename.endswith("/data.pkl") else data)


def test_damaged_files_are_refused(tmp_path):
    torch.save({"w": torch.arange(16, dtype=torch.float32).reshape(4, 4)}, tmp_path / "good.pt")
    raw = (tmp_path / "good.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(zipfile.BadZipFile):
        load_torch_zip(tmp_path / "cut.pt")
    # a size that reaches past the storage (16 elements) would read foreign memory: refused
    _rewrite_pickle(tmp_path / "good.pt", tmp_path / "past.pt", lambda d: d.replace(b"K\x04K\x04", b"K\x04K\x08", 1))
    with pytest.raises(pickle.UnpicklingError, match="past its storage"):
        load_torch_zip(tmp_path / "past.pt")
    # a storage whose bytes do not match its element count
    with zipfile.ZipFile(tmp_path / "good.pt") as zin, zipfile.ZipFile(tmp_path / "short.pt", "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            zout.writestr(info, data[:-4] if info.filename.endswith("/data/0") else data)
    with pytest.raises(pickle.UnpicklingError, match="bytes for 16 elements"):
        load_torch_zip(tmp_path / "short.pt")
    with zipfile.ZipFile(tmp_path / "nopkl.zip", "w") as z:
        z.writestr("x/other.txt", "hello")
    with pytest.raises(pickle.UnpicklingError, match="not a torch.save file"):
        load_torch_zip(tmp_path / "nopkl.zip")
