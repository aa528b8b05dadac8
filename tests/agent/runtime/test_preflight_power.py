"""The preflight's power-model check as a real ``ewr agent`` process against sim_bridge: a [power_calibration]
that the configured model is far from BLOCKs the check (exit 4) and the run (never armed)."""

from __future__ import annotations

import pytest

from agent.adapters.toml_config import REPO_ROOT
from tests.agent.runtime.simproc import running_sim
from tests.agent.runtime.test_preflight import _events, _ewr_agent, _ewr_agent_here, _lines

CALIBRATION = """
[power_calibration]
airframe = "test airframe"
sources = ["a.tlog"]
legs = 6
cruise_power_w = 400.0
hover_power_w = 350.0
fit_rel_error = 0.01
margin_rel = 0.05
"""


@pytest.mark.timeout(300)
def test_a_calibration_far_from_the_model_blocks_the_check_and_the_run(tmp_path, capsys):
    uav = tmp_path / "uav.toml"
    uav.write_text((REPO_ROOT / "configs" / "uav.toml").read_text() + CALIBRATION)
    with running_sim(duration_s=3600, speedup=40.0, extra=("--profile", "ardupilot")) as port:
        chk = _ewr_agent_here(capsys, port, tmp_path, "--check", "--model-config", str(uav))
        run = _ewr_agent(port, tmp_path, "--model-config", str(uav))      # a real process: a blocked run exits 4
    rows = _lines(chk.stdout)
    assert chk.returncode == 4, chk.stdout + chk.stderr
    assert rows["power model"][0] == "BLOCK" and "test airframe" in rows["power model"][1], chk.stdout
    assert run.returncode == 4, run.stdout[-2000:] + run.stderr[-2000:]
    assert "power model" in run.stderr and "Traceback" not in run.stderr
    ev = _events(tmp_path / "flight.jsonl")
    assert not any(e["event"] == "sortie_start" for e in ev)     # never armed
