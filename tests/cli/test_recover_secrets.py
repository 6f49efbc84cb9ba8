"""`dat-mesh recover` deletes the secrets a killed run left of its own credentials, and
never those a user made with `dat-mesh creds`."""

from __future__ import annotations

import json

from dat_mesh.cli.recover import _own_creds


def test_only_the_runs_own_credentials_count_as_its_own(tmp_path):
    run = tmp_path / "run"
    (run / "creds" / "agent-1").mkdir(parents=True)
    assert not _own_creds(run)  # no run.json: nothing is known, nothing goes
    (run / "run.json").write_text(json.dumps({"creds": str(run / "creds"),
                                              "creds_made_by_run": True}))
    assert _own_creds(run)
    # the user's, from `dat-mesh creds`, handed to the run with --creds
    (run / "run.json").write_text(json.dumps({"creds": str(run / "creds"),
                                              "creds_made_by_run": False}))
    assert not _own_creds(run)
    (run / "run.json").write_text("[1, 2]")
    assert not _own_creds(run)
