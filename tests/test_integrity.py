"""SHA-256 checksums of checkpoints, exports and behavior policies: a flipped byte is refused."""

import glob
import os
import shutil

import pytest

from rdm_jax import behavior, integrity
from rdm_jax import checkpoint as ckpt

HERE = os.path.dirname(__file__)
MAZE = os.path.join(HERE, "..", "rdm_jax", "checkpoints", "maze2d-umaze")
POLICY = os.path.join(HERE, "..", "rdm_jax", "policies", "hopper", "step_0000000000.msgpack")


def _flip_byte(path: str, offset: int = 0) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0x01]))


def _largest_file(folder: str) -> str:
    files = [f for f in glob.glob(os.path.join(folder, "**", "*"), recursive=True)]
    return max((f for f in files if os.path.isfile(f)), key=os.path.getsize)


def test_shipped_artifacts_carry_checksums_that_verify():
    for step in glob.glob(os.path.join(HERE, "..", "rdm_jax", "checkpoints", "*", "*")):
        assert integrity.verify_folder(step), step
    policies = glob.glob(os.path.join(HERE, "..", "rdm_jax", "policies", "*", "*.msgpack"))
    assert len(policies) > 10
    for p in policies:
        assert integrity.verify_file(p), p


def test_byte_flipped_checkpoint_is_refused_naming_the_file(tmp_path):
    copy = str(tmp_path / "maze")
    shutil.copytree(MAZE, copy)
    (step,) = os.listdir(copy)
    ckpt.load_checkpoint(copy)  # intact: loads
    ckpt.load_checkpoint(copy)  # loading does not change the files it verifies
    victim = _largest_file(os.path.join(copy, step, "params"))
    _flip_byte(victim, os.path.getsize(victim) // 2)
    with pytest.raises(integrity.ChecksumError, match=f"{victim} is damaged"):
        ckpt.load_checkpoint(copy)


def test_export_writes_checksums_and_a_removed_file_is_refused(tmp_path):
    out = ckpt.export_planner(MAZE, str(tmp_path / "export"))
    assert os.path.isfile(os.path.join(out, integrity.SUMS_FILE))
    ckpt.load_checkpoint(str(tmp_path / "export"))
    victim = _largest_file(os.path.join(out, "normalizers"))
    os.remove(victim)
    with pytest.raises(integrity.ChecksumError, match=f"{victim} is listed .* but missing"):
        ckpt.load_checkpoint(str(tmp_path / "export"))


def test_byte_flipped_policy_is_refused_naming_the_file(tmp_path):
    path = str(tmp_path / os.path.basename(POLICY))
    shutil.copy(POLICY, path)
    shutil.copy(POLICY + integrity.SUFFIX, path + integrity.SUFFIX)
    spec = behavior.read_policy(path).spec
    _flip_byte(path, os.path.getsize(path) - 5)  # inside the weights
    with pytest.raises(integrity.ChecksumError, match=f"{path} is damaged"):
        behavior.read_policy(path)
    # save_policy writes the sidecar, so a re-saved policy verifies again.
    loaded = behavior.read_policy(POLICY)
    behavior.save_policy(path, spec, loaded.params, loaded.info)
    assert integrity.verify_file(path)
    assert behavior.read_policy(path).spec == spec


def test_write_atomic_text_and_bytes_replace_the_file(tmp_path):
    path = tmp_path / "a.txt"
    integrity.write_atomic(path, "one\n")
    integrity.write_atomic(path, "two\r\n")  # newline="": written as given
    assert path.read_bytes() == b"two\r\n"
    integrity.write_atomic(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert os.listdir(tmp_path) == ["a.txt"]  # no temporary file left behind


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_atomic_path_failure_keeps_the_old_file_and_no_temp(tmp_path, exc):
    path = tmp_path / "a.txt"
    integrity.write_atomic(path, "old")
    with pytest.raises(exc, match="crash"), integrity.atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write("half")
        raise exc("crash")
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["a.txt"]


def test_atomic_path_names_a_missing_directory(tmp_path):
    missing = tmp_path / "no"
    with pytest.raises(FileNotFoundError, match=f"directory '{missing}' does not exist"):
        integrity.write_atomic(missing / "a.txt", "x")


def _without_sums(tmp_path) -> tuple[str, str]:
    """A copy of the shipped maze checkpoint whose SHA256SUMS is removed: (copy, step dir)."""
    copy = str(tmp_path / "maze")
    shutil.copytree(MAZE, copy)
    (step,) = os.listdir(copy)
    os.remove(os.path.join(copy, step, integrity.SUMS_FILE))
    return copy, os.path.join(copy, step)


def test_checkpoint_without_sums_is_refused_unless_allowed(tmp_path):
    copy, step_dir = _without_sums(tmp_path)
    for load in (ckpt.load_checkpoint, lambda p: ckpt.export_planner(p, str(tmp_path / "x"))):
        with pytest.raises(integrity.UnverifiedError, match=f"{step_dir} has no SHA256SUMS") as e:
            load(copy)
        assert "allow_unverified=True" in str(e.value) and "--allow_unverified" in str(e.value)
    assert not os.path.exists(tmp_path / "x")  # refused before anything was written
    loaded = ckpt.load_checkpoint(copy, allow_unverified=True)  # on purpose: loads
    assert loaded.config == ckpt.load_checkpoint(MAZE).config
    # Writing its sums (the checkpoint is known good) makes it verify again.
    integrity.write_folder_sums(step_dir)
    assert integrity.verify_folder(step_dir)
    ckpt.load_checkpoint(copy)


def test_entry_points_refuse_an_unverified_checkpoint_naming_the_flag(tmp_path):
    from experiments import from_config
    from experiments.configs import maze2d

    copy, step_dir = _without_sums(tmp_path)
    config = maze2d.get_config()
    with pytest.raises(integrity.UnverifiedError, match="--allow_unverified") as e:
        from_config.load_for_eval(config, copy)
    assert step_dir in str(e.value)
    loaded, _ = from_config.load_for_eval(config, copy, allow_unverified=True)
    assert loaded.meta["step"] == int(os.path.basename(step_dir))


def test_policy_without_sum_is_refused_unless_allowed(tmp_path):
    path = str(tmp_path / os.path.basename(POLICY))
    shutil.copy(POLICY, path)  # no .sha256 beside it
    with pytest.raises(integrity.UnverifiedError, match=f"{path} has no .*allow_unverified=True"):
        behavior.read_policy(path)
    with pytest.raises(integrity.UnverifiedError, match="allow_unverified=True"):
        behavior.load_policy(path)
    assert behavior.read_policy(path, allow_unverified=True).spec == (
        behavior.read_policy(POLICY).spec
    )
    assert not integrity.verify_file(path, allow_unverified=True)
