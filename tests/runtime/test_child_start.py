"""child_context: children fork from a clean server that has the parent's dualtwin modules imported, and
they still see their real parent; a script's own functions are targets; a child's own children, and any
child asked to, are spawned.

Each case runs in a fresh owner process (a script run by path, as a user's would be), so that what the
fork server preloads is what that owner had imported, whatever this test process has."""

import json
import os
import subprocess
import sys

import pytest

from dualtwin.runtime.child_start import NESTED_START_METHOD, START_METHOD, preloaded_modules

OWNER = """
import json, multiprocessing, os, sys, threading

from dualtwin.runtime.child_start import child_context


def probe(out):
    parent = multiprocessing.parent_process()
    out.put({
        "remote_imported": "dualtwin.sides.remote" in sys.modules,  # before this target imported anything
        "operator_imported": "dualtwin.sides.operator" in sys.modules,
        "threads": threading.active_count(),
        "parent_pid": parent.pid if parent is not None else None,
        "start_method": multiprocessing.get_start_method(allow_none=True),
    })


def run(context, target, *args):
    out = context.Queue()
    process = context.Process(target=target, args=(out, *args))
    process.start()
    report = out.get(timeout=60)
    process.join(10)
    assert process.exitcode == 0, process.exitcode
    return report


def middle(out, method):
    # A child's own child (spawned unless told otherwise): what the child has imported does not matter.
    import dualtwin.sides.operator  # noqa: F401

    out.put(run(child_context(method), probe))


if __name__ == "__main__":
    if sys.argv[1] == "early":  # the server imports it, this process never does
        from dualtwin.runtime.child_start import start_child_server

        start_child_server(["dualtwin.sides.remote"])
    else:
        import dualtwin.sides.remote  # noqa: F401  (only here: importing this script does not import it)

    method = None if sys.argv[1] in ("default", "early") else sys.argv[1]
    child = run(child_context(method), probe)
    grandchild = run(child_context(method), middle, method)
    print(json.dumps({
        "owner_pid": os.getpid(),
        "owner_imported_remote": "dualtwin.sides.remote" in sys.modules,
        "child": child,
        "grandchild": grandchild,
    }))
"""


def _owner(tmp_path, method: str) -> dict:
    script = tmp_path / "owner.py"
    script.write_text(OWNER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    done = subprocess.run(
        [sys.executable, str(script), method], capture_output=True, text=True, env=env, timeout=180
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_a_child_starts_with_its_parents_modules_imported_one_thread_and_its_real_parent(tmp_path):
    report = _owner(tmp_path, "default")
    assert report["child"] == {
        "remote_imported": True,  # the fork server imported it (the owner had): the child did not
        "operator_imported": False,  # nobody had
        "threads": 1,
        "parent_pid": report["owner_pid"],  # its real parent, not the fork server
        "start_method": START_METHOD,
    }
    grandchild = report["grandchild"]  # a child's child: spawned, a fresh interpreter
    assert grandchild["start_method"] == NESTED_START_METHOD == "spawn"
    assert not grandchild["remote_imported"] and not grandchild["operator_imported"]
    assert grandchild["threads"] == 1 and grandchild["parent_pid"] not in (None, report["owner_pid"])


def test_a_server_started_early_preloads_what_it_was_given_and_later_calls_change_nothing(tmp_path):
    report = _owner(tmp_path, "early")
    assert report["owner_imported_remote"] is False
    assert report["child"]["remote_imported"] is True  # from the early server's preload
    assert report["child"]["operator_imported"] is False and report["child"]["start_method"] == START_METHOD


@pytest.mark.slow
def test_spawn_by_name_starts_a_fresh_interpreter_with_nothing_preloaded(tmp_path):
    report = _owner(tmp_path, "spawn")
    assert report["child"] == {
        "remote_imported": False,
        "operator_imported": False,
        "threads": 1,
        "parent_pid": report["owner_pid"],
        "start_method": "spawn",
    }


def test_the_preload_is_the_main_script_then_the_dualtwin_modules_imported_here():
    first, *names = preloaded_modules()
    assert first == "__main__"  # a script's own functions can be targets, as with spawn
    assert "dualtwin.runtime.child_start" in names
    assert all(name == "dualtwin" or name.startswith("dualtwin.") for name in names)
    assert "dualtwin.__main__" not in names  # importing it runs the command line
    assert names == sorted(names)
