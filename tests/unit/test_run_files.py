"""A joined host's share of the run folder (deploy/run_files.py): what it sends, what the base accepts."""

from __future__ import annotations

import json

from deploy.run_files import accept, collect, encode, host_label


def test_collect_takes_the_services_stats_and_the_pids_ledgers_only(tmp_path):
    (tmp_path / "stats").mkdir()
    (tmp_path / "published").mkdir()
    for name in ("world", "driver-0", "controller"):
        (tmp_path / "stats" / f"{name}.json").write_text(json.dumps({"service": name}))
    for name in ("world-11", "driver-0-12", "controller-13"):
        (tmp_path / "published" / f"{name}.json").write_text("{}")
    files = collect(tmp_path, ["world", "driver-0", "driver-1"], [11, 12])
    assert sorted(files) == ["published/driver-0-12.json", "published/world-11.json",
                             "stats/driver-0.json", "stats/world.json"]


def test_accept_writes_new_files_leaves_equal_ones_and_refuses_the_rest(tmp_path):
    (tmp_path / "stats").mkdir()
    (tmp_path / "stats" / "world.json").write_text('{"t": 1}')
    payload = encode(host_label("robot host", 7), {
        "stats/world.json": '{"t": 1}',  # the same: one folder for both hosts
        "stats/driver-0.json": '{"service": "driver-0"}',
        "published/world-11.json": "{}",
        "../summary.json": "{}",  # outside the two folders
        "stats/../../x.json": "{}",
        "logs/world.log": "{}",
        "stats/tracker.json": "not json",
    })
    host, written, refused = accept(tmp_path, payload, {"world", "driver-0", "tracker"})
    assert host == "robot_host-7"
    assert written == ["stats/driver-0.json", "published/world-11.json"]
    assert len(refused) == 4 and not (tmp_path.parent / "x.json").exists()
    # a joined host cannot rewrite the files of a service it did not run
    _, written, refused = accept(tmp_path, encode("h", {"stats/controller.json": "{}",
                                                        "published/controller-5.json": "{}"}), {"world"})
    assert written == [] and len(refused) == 2 and not (tmp_path / "stats" / "controller.json").exists()
    assert json.loads((tmp_path / "stats" / "driver-0.json").read_text()) == {"service": "driver-0"}
    assert accept(tmp_path, b"not json", set())[2] and accept(tmp_path, b'{"host": "h", "files": []}', set())[2]
