import logging
import warnings

from topic_rl.logs import MANISKILL_LOGGER, library_logs_to


def test_library_chatter_goes_to_the_log_file_the_projects_own_warnings_do_not(tmp_path, monkeypatch, capsys):
    shown = []
    monkeypatch.setattr(warnings, "showwarning", lambda message, *args, **kwargs: shown.append(str(message)))
    path = library_logs_to(tmp_path / "library.log")
    logging.getLogger(MANISKILL_LOGGER).warning("No initial pose set for actor builder of goal_region")
    # what Python calls to display a warning: a library's goes to the file, the project's is shown
    warnings.showwarning("Failed to find system libvulkan", UserWarning,
                         "/somewhere/site-packages/sapien/_vulkan_tricks.py", 42)
    warnings.showwarning("policy.head=diffusion with train.action_norm=false", UserWarning,
                         "/somewhere/recipes/utils.py", 30)
    for handler in logging.getLogger(MANISKILL_LOGGER).handlers:
        handler.flush()
    text = path.read_text()
    assert "goal_region" in text and "libvulkan" in text and "action_norm" not in text
    assert shown == ["policy.head=diffusion with train.action_norm=false"]
    assert "goal_region" not in capsys.readouterr().err
