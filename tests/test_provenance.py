"""Which code made a result: the commit of the checkout torchcell is imported from."""

import shutil
import subprocess

import pytest

import torchcell
from torchcell import provenance


def test_the_code_version_is_the_checkouts_commit():
    if shutil.which("git") is None or not provenance._in_checkout():
        pytest.skip("torchcell is not imported from a git checkout here")
    head = subprocess.run(
        ["git", "-C", str(provenance.ROOT), "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    code = provenance.code_version()
    assert code["version"] == torchcell.__version__
    assert code["commit"] == head and len(head) == 40
    assert isinstance(code["dirty"], bool)


def test_outside_a_checkout_no_commit_is_claimed(tmp_path, monkeypatch):
    # An installed copy (or a folder that is not the checkout's top) names no commit, not
    # the commit of some repository that happens to hold it.
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    assert provenance.code_version() == {
        "version": torchcell.__version__,
        "commit": None,
        "dirty": None,
    }
    if shutil.which("git") is None:
        return
    inner = tmp_path / "site-packages"
    inner.mkdir()
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    monkeypatch.setattr(provenance, "ROOT", inner)
    assert provenance.code_version()["commit"] is None


def test_a_git_that_fails_to_run_names_no_commit(monkeypatch):
    def broken(*args, **kwargs):
        raise subprocess.TimeoutExpired("git", 10)

    monkeypatch.setattr(provenance.subprocess, "run", broken)
    assert provenance.code_version()["commit"] is None
    monkeypatch.setattr(
        provenance.subprocess, "run", lambda *a, **k: (_ for _ in ()).throw(OSError)
    )
    assert provenance.code_version()["commit"] is None
