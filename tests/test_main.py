"""``python -m sb3_dcrl``: the main job trains, evaluates and saves without overwriting an earlier model."""

from __future__ import annotations

from sb3_dcrl.__main__ import free_zip_path, main


def test_free_zip_path_keeps_existing_files(tmp_path) -> None:
    assert free_zip_path(tmp_path / "model") == tmp_path / "model.zip"
    (tmp_path / "model.zip").write_bytes(b"earlier")
    (tmp_path / "model_1.zip").write_bytes(b"earlier too")
    assert free_zip_path(tmp_path / "model") == tmp_path / "model_2.zip"
    assert free_zip_path(tmp_path / "model.zip") == tmp_path / "model_2.zip"


def test_a_rerun_saves_beside_the_earlier_model(tmp_path, capsys) -> None:
    args = ["--steps", "4", "--eval-episodes", "1", "--save", str(tmp_path / "m"), "--hyperparams", '{"batch_size": 32}']
    main(args)
    first = (tmp_path / "m.zip").read_bytes()
    main(args)
    assert (tmp_path / "m.zip").read_bytes() == first
    assert (tmp_path / "m_1.zip").is_file()
    assert f"model saved to {tmp_path / 'm_1.zip'}" in capsys.readouterr().out
