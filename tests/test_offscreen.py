"""Offscreen rendering without the SDL "XDG_RUNTIME_DIR is invalid" message (dsmop_torchrl/envs/offscreen.py)."""
import os


def test_rendering_is_quiet_and_draws_without_xdg_runtime_dir(monkeypatch, capfd):
    from dsmop_torchrl.envs import make_merge_env
    from dsmop_torchrl.envs.offscreen import quiet_offscreen_rendering

    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    private = quiet_offscreen_rendering()
    assert "dsmop-xdg-runtime-" in private
    env = make_merge_env("high", seed=1, render_mode="rgb_array")
    env.reset()
    frame = env.render()  # SDL's display init reads XDG_RUNTIME_DIR here (its message goes to fd 2)
    env.close()
    assert frame.shape[-1] == 3 and frame.std() > 0  # a drawn frame
    out, err = capfd.readouterr()
    assert "XDG_RUNTIME_DIR" not in out + err


def test_a_set_xdg_runtime_dir_is_left_alone(tmp_path, monkeypatch):
    from dsmop_torchrl.envs.offscreen import quiet_offscreen_rendering

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert quiet_offscreen_rendering() == str(tmp_path) and os.environ["XDG_RUNTIME_DIR"] == str(tmp_path)
    monkeypatch.setenv("XDG_RUNTIME_DIR", "")  # empty counts as unset
    private = quiet_offscreen_rendering()
    assert private != "" and os.path.isdir(private) and os.stat(private).st_mode & 0o777 == 0o700
