"""The command line's paths and options: every output is checked before any work, a path the file system refuses
is one line naming the option, options are not abbreviated and ``--help`` shows the defaults."""

import argparse
import errno
from pathlib import Path

import pytest

import hybrid.cli as cli
import hybrid.sim.devices
from hybrid.cli import main

COMMANDS = ("drive", "simulate", "fit-recorded", "apply", "reproduce")


@pytest.fixture
def no_work(monkeypatch):
    """Every command's work (and the device setup before it) raises, so a check that comes too late fails."""
    def refuse(*args, **kwargs):
        raise AssertionError("the command started its work")

    for name in ("_drive", "_simulate", "_fit_recorded", "_apply", "_reproduce", "enable_compilation_cache"):
        monkeypatch.setattr(cli, name, refuse)
    monkeypatch.setattr(hybrid.sim.devices, "use_host_devices", refuse)


def _command(name, out, tmp_path):
    """``name``'s command line writing to ``out``, its inputs in ``tmp_path``."""
    return {
        "drive": ["drive", "--out", str(out)],
        "simulate": ["simulate", "--out", str(out)],
        "fit-recorded": ["fit-recorded", "--highd", str(tmp_path), "--out", str(out)],
        "apply": ["apply", "--model", str(tmp_path / "model.npz"), "--highd", str(tmp_path), "--out", str(out)],
        "reproduce": ["reproduce", "--quick", "--out", str(out)],
    }[name]


def _bad_outputs(tmp_path, png):
    """``{case: (out, words the error must hold)}`` of outputs no command can write; ``png`` names a file."""
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    name = "drive.png" if png else "results"
    cases = {
        "under a file": (a_file / "sub" / name, "is a file, not a folder"),
        "too long": (tmp_path / ("x" * 5000) / name, "File name too long"),
        "name over 255 bytes": (tmp_path / ("é" * 130) / name, "File name too long"),
    }
    if png:
        (tmp_path / "folder.png").mkdir()
        cases["a folder"] = (tmp_path / "folder.png", "it is a folder")
    else:
        cases["a file"] = (a_file, "it is a file, not a folder")
    return cases


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", ["under a file", "too long", "name over 255 bytes", "a file or folder"])
def test_an_output_that_cannot_be_written_is_one_line_before_any_work(command, case, tmp_path, capsys, no_work):
    cases = _bad_outputs(tmp_path, png=command == "drive")
    key = case if case in cases else ("a folder" if command == "drive" else "a file")
    out, words = cases[key]
    assert main(_command(command, out, tmp_path)) == 2
    err = capsys.readouterr().err
    assert err.startswith("hybrid-intent: error: --out '") and err.count("\n") == 1, err
    assert words in err and "Traceback" not in err
    assert len(err) < 400  # a 5000-character path is shortened
    assert str(out)[:40] in err and str(out)[-40:] in err


@pytest.mark.parametrize("command", COMMANDS)
def test_a_folder_that_cannot_be_written_into_is_found_before_any_work(command, tmp_path, monkeypatch, capsys,
                                                                       no_work):
    # /proc refuses new folders even to root; a permission error is what a read-only folder gives a user.
    assert main(_command(command, Path("/proc/self/hybrid-intent/drive.png"), tmp_path)) == 2
    assert "'/proc/self' cannot be written into" in capsys.readouterr().err

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(cli.tempfile, "mkdtemp", denied)
    assert main(_command(command, tmp_path / "new" / "drive.png", tmp_path)) == 2
    err = capsys.readouterr().err
    assert f"{str(tmp_path)!r} cannot be written into (Permission denied)" in err and err.count("\n") == 1


@pytest.mark.parametrize(("command", "subfolder"), [("fit-recorded", "figures"), ("apply", "figures"),
                                                    ("reproduce", "figures"), ("reproduce", "stages")])
def test_a_subfolder_the_command_writes_that_is_a_file_is_found_before_any_work(command, subfolder, tmp_path,
                                                                              capsys, no_work):
    out = tmp_path / "out"
    out.mkdir()
    (out / subfolder).write_text("")
    assert main(_command(command, out, tmp_path)) == 2
    assert f"{str(out / subfolder)!r} is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("command", COMMANDS)
def test_outputs_that_can_be_written_go_on_to_the_work(command, tmp_path, monkeypatch):
    ran = []
    for name in ("_drive", "_simulate", "_fit_recorded", "_apply", "_reproduce"):
        monkeypatch.setattr(cli, name, lambda args: ran.append(args.out) or 0)
    monkeypatch.setattr(hybrid.sim.devices, "use_host_devices", lambda n: None)
    monkeypatch.setattr(cli, "enable_compilation_cache", lambda: None)
    existing = tmp_path / "old.png"
    existing.write_bytes(b"")  # drive overwrites its figure; the folder commands resume or add to a folder
    outs = [existing, tmp_path / "new" / "deeper" / "d.png"] if command == "drive" else [tmp_path,
                                                                                          tmp_path / "a" / "b"]
    for out in outs:
        assert main(_command(command, out, tmp_path)) == 0
    assert ran == outs
    assert not (tmp_path / "new").exists() and not (tmp_path / "a").exists()  # checking creates nothing
    assert [p.name for p in tmp_path.iterdir()] == ["old.png"]  # nor leaves a probe behind


@pytest.mark.parametrize("command, option", [("fit-recorded", "--highd"), ("fit-recorded", "--test"),
                                             ("apply", "--model"), ("apply", "--highd"), ("reproduce", "--data"),
                                             ("reproduce", "--out-of-family-data")])
def test_an_input_path_too_long_names_its_option(command, option, tmp_path, capsys, no_work):
    line = _command(command, tmp_path / "out", tmp_path)
    long = str(tmp_path / ("y" * 300))
    if option in line:
        line[line.index(option) + 1] = long
    else:
        line += [option, long]
    assert main(line) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"hybrid-intent: error: {option} '") and "File name too long" in err
    assert err.count("\n") == 1


def test_an_os_error_reading_or_writing_is_one_line(tmp_path, monkeypatch, capsys):
    import hybrid.data.dataset_io

    monkeypatch.setattr(hybrid.sim.devices, "use_host_devices", lambda n: None)
    monkeypatch.setattr(cli, "enable_compilation_cache", lambda: None)

    def unreadable(path):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(hybrid.data.dataset_io, "load_dataset", unreadable)
    assert main(["reproduce", "--data", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"hybrid-intent: error: {str(tmp_path)!r}: Permission denied\n"

    def disk_full(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(args.out / "report.md"))

    monkeypatch.setattr(cli, "_reproduce", disk_full)
    assert main(["reproduce", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err == f"hybrid-intent: error: reproduce: {str(tmp_path / 'out' / 'report.md')!r}: No space left on device\n"


@pytest.mark.parametrize("line, command, close", [
    (["simulate", "--driver", "2"], "simulate", "--drivers"),
    (["simulate", "--hour=1"], "simulate", "--hours"),
    (["reproduce", "--quic"], "reproduce", "--quick"),
    (["drive", "--sped", "3"], "drive", "--speed"),
    (["fit-recorded", "--highd", "x", "--objectiv", "latent"], "fit-recorded", "--objective"),
    (["apply", "--model", "m", "--highd", "x", "--min-alert", "0"], "apply", "--min-alert-duration"),
])
def test_options_are_not_abbreviated_and_a_typo_shows_its_commands_usage(line, command, close, capsys, no_work):
    with pytest.raises(SystemExit) as err:
        main(line)
    assert err.value.code == 2
    text = capsys.readouterr().err
    assert text.startswith(f"usage: hybrid-intent {command} ")
    assert f"hybrid-intent {command}: error: unrecognized arguments: {line[-2] if len(line) > 2 else ''}" in text
    assert f"did you mean {close}?" in text


def test_an_unknown_option_far_from_any_gets_no_suggestion(capsys, no_work):
    with pytest.raises(SystemExit):
        main(["simulate", "--bogus"])
    text = capsys.readouterr().err
    assert "unrecognized arguments: --bogus" in text and "did you mean" not in text
    with pytest.raises(SystemExit) as err:
        main(["--hel", "simulate"])  # the top-level parser does not abbreviate either: --hel is not --help
    assert err.value.code == 2
    text = capsys.readouterr()
    assert text.out == "" and "usage: hybrid-intent [-h]" in text.err and "--hel" in text.err


def _subparsers():
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_each_default_once(command, capsys):
    with pytest.raises(SystemExit) as err:
        main([command, "--help"])
    assert err.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())
    sub = _subparsers()[command]
    assert sub.allow_abbrev is False
    formatter = sub._get_formatter()
    checked = 0
    for action in sub._actions:
        if not action.option_strings or action.default is None or isinstance(action.default, bool):
            continue
        if action.default == argparse.SUPPRESS:
            continue
        text = " ".join(formatter._expand_help(action).split())
        assert text in shown
        value = str(action.default)
        assert f"(default: {value})" in text or "default" in action.help.lower(), (action.dest, text)
        assert text.lower().replace(f"(default: {value.lower()})", "(default)").count("default") == 1, text
        checked += 1
    assert checked >= 1


def test_help_shows_the_defaults_a_user_looks_for(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    assert "hours per driver (all sessions) (default: 2.0)" in shown
    assert "seed of the whole run (default: 0)" in shown
    assert "dataset folder (default: data/synthetic)" in shown
    assert "(default: one per core)" in shown and "(default: None)" not in shown and "False" not in shown


@pytest.fixture
def no_setup(monkeypatch):
    monkeypatch.setattr(hybrid.sim.devices, "use_host_devices", lambda n: None)
    monkeypatch.setattr(cli, "enable_compilation_cache", lambda: None)


def test_ctrl_c_stops_a_command_with_one_line_and_exit_130(tmp_path, monkeypatch, capsys, no_setup):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_reproduce", interrupted)
    try:
        code = main(["reproduce", "--out", str(tmp_path / "out")])
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C came through as a traceback")
    assert code == 130
    err = capsys.readouterr().err
    assert err.startswith("hybrid-intent: reproduce interrupted by SIGINT;") and err.count("\n") == 1


def test_sigterm_stops_a_command_ends_its_workers_and_exits_143(tmp_path, monkeypatch, capsys, no_setup):
    import multiprocessing
    import os
    import signal
    import time

    workers = []

    def run_with_a_worker(args):
        worker = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(60,), daemon=True)
        worker.start()
        workers.append(worker)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(30)  # the signal stops this at once
        return 0

    class NotHandled(Exception):
        pass

    def not_handled(signum, frame):
        raise NotHandled  # what this test's process does with a SIGTERM that main leaves alone

    monkeypatch.setattr(cli, "_reproduce", run_with_a_worker)
    before = signal.signal(signal.SIGTERM, not_handled)
    try:
        started = time.perf_counter()
        try:
            code = main(["reproduce", "--out", str(tmp_path / "out")])
        except NotHandled:
            pytest.fail("SIGTERM was not handled by the command")
        after = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, before)
        for worker in workers:
            worker.kill()
    assert code == 143
    assert time.perf_counter() - started < 20
    err = capsys.readouterr().err
    assert err.startswith("hybrid-intent: reproduce interrupted by SIGTERM, ended 1 worker process(es);"), err
    assert err.count("\n") == 1
    assert not workers[0].is_alive() and workers[0].exitcode == -signal.SIGTERM
    assert after is not_handled  # the handlers are put back
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
