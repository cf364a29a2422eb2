"""`blochmap status` on folders that no watcher serves (the served inbox: tests/service/test_watch.py)."""
import json

from blochmap.service.cli import main
from blochmap.service.watch import Inbox


def test_a_folder_never_watched_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "README.md").write_text("not a scan")
    for options in ([], ["--json"]):
        assert main(["status", str(tmp_path / "notes"), *options]) == 2
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert captured.out == "" and len(lines) == 1
        assert lines[0].startswith("blochmap: error:") and "is not a watched inbox" in lines[0]
    assert sorted(path.name for path in (tmp_path / "notes").iterdir()) == ["README.md"]


def test_a_watched_inbox_without_jobs_is_listed(tmp_path, capsys):
    inbox = Inbox.open(str(tmp_path / "in"), str(tmp_path / "out"))
    (inbox.root / "scan.h5").write_bytes(b"")
    assert main(["status", str(inbox.root), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pending"] == ["scan.h5"]
