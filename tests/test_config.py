"""Config validation: defaults from Table 2, and every error names its key path."""

from importlib import resources
from pathlib import Path

import pytest

from hil import config
from hil.errors import ConfigError


def _base():
    return {"trajectory": {"kind": "joint_ptp", "points": [[0, 0, 0], [0.1, 0.1, 0.1]]}}


def test_defaults_follow_table_2():
    cfg = config.from_dict(_base())
    assert (cfg.control.K1, cfg.control.K2, cfg.period_s) == (90.0, 2000.0, 0.001)
    assert all(j.g == 700.0 for j in cfg.joints)
    assert cfg.n_joints == 3


def test_scenarios_by_name():
    assert {"paper-fig15", "paper-fig16"} <= set(config.scenario_names())
    cfg, text = config.load("paper-fig15")
    assert cfg.emulator.payload.mass == 1.0 and "limits" in text and cfg.limits


@pytest.mark.parametrize("patch,path", [
    (lambda d: d.update(bogus=1), "bogus"),
    (lambda d: d.update(joints=[{"name": "a", "node_id": 0, "J_n": -1}]), "joints[0].J_n"),
    (lambda d: d.update(control={"K1": "fast"}), "control.K1"),
    (lambda d: d["trajectory"].update(points=[[0, 0]]), "trajectory.points[0]"),
    (lambda d: d.update(buses={"control": {"channel": "vcan0", "udp_port": 80}}), "buses.control.udp_port"),
])
def test_errors_name_the_key_path(patch, path):
    d = _base()
    patch(d)
    with pytest.raises(ConfigError) as e:
        config.from_dict(d, "x.yaml")
    assert e.value.key_path == f"x.yaml:{path}", str(e.value)
    assert "expected" in str(e.value)


@pytest.mark.parametrize("emulator,key,says", [
    ({"substeps": 4, "pll_substeps": 6}, "pll_substeps", "expected a multiple of emulator.substeps (4), got 6"),
    ({"substeps": 2}, "substeps", "expected >= 4 for pll_bandwidth 2000"),  # kp dt = 2 bw T / steps <= 1
    ({"substeps": 2, "pll_substeps": 2}, "pll_substeps", "expected >= 4 for pll_bandwidth 2000"),
])
def test_the_encoder_pll_steps_are_checked(emulator, key, says):
    with pytest.raises(ConfigError) as e:
        config.from_dict({**_base(), "emulator": emulator}, "x.yaml")
    assert e.value.key_path == f"x.yaml:emulator.{key}" and says in str(e.value), str(e.value)
    config.from_dict({**_base(), "emulator": {"substeps": 2, "pll_substeps": 4}}, "x.yaml")  # stable


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ConfigError) as e:
        config.load("paper-fig99")
    assert "paper-fig15" in str(e.value)


def test_missing_urdf(tmp_path):
    cfg = config.from_dict({**_base(), "robot": {"urdf": str(tmp_path / "nope.urdf")}})
    with pytest.raises(ConfigError) as e:
        config.urdf_path(cfg)
    assert e.value.key_path == "robot.urdf"


def test_bad_yaml_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("trajectory: [unclosed\n")
    with pytest.raises(ConfigError):
        config.load(str(p))


def test_joint_count_comes_from_config():
    from hil.kinematics import load_model

    cfg = config.from_dict({**_base(), "joints": [{"name": "base_yaw", "node_id": 0, "J_n": 1.0}],
                            "trajectory": {"kind": "joint_ptp", "points": [[0.0]]}})
    with pytest.raises(ConfigError) as e:
        load_model(config.urdf_path(cfg), [j.name for j in cfg.joints])
    assert e.value.key_path == "joints"


def test_error_says_expected_once(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: bad\ntrajectory: {kind: joint_ptp, points: [[0, 0]]}\n")
    with pytest.raises(ConfigError) as e:
        config.load(str(p))
    assert str(e.value).endswith("trajectory.points[0]: expected 3 joint values")


def test_hil_scenarios_lists_every_shipped_scenario_with_its_description():
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "hil.cli", "scenarios", "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [x["name"] for x in rows] == config.scenario_names()
    assert all(x["description"] for x in rows)


@pytest.mark.parametrize("patch,path,near", [
    (lambda d: d.update(emulatr={}), "emulatr", "'emulator'"),
    (lambda d: d.update(control={"K3": 1}), "control.K3", "'K2' or 'K1'"),
    (lambda d: d.update(joints=[{"name": "a", "node_id": 0, "J_n": 1, "gera_ratio": 3}]), "joints[0].gera_ratio",
     "'gear_ratio'"),
])
def test_a_typo_gets_a_did_you_mean(patch, path, near):
    d = _base()
    patch(d)
    with pytest.raises(ConfigError) as e:
        config.from_dict(d, "x.yaml")
    assert e.value.key_path == f"x.yaml:{path}" and f"did you mean {near}?" in str(e.value), str(e.value)


def test_scenarios_show_prints_the_resolved_config_and_hil_config_a_logs():
    import subprocess
    import sys

    import yaml

    r = subprocess.run([sys.executable, "-m", "hil.cli", "scenarios", "--show", "paper-fig15"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    shown = config.from_dict(yaml.safe_load(r.stdout), "shown")
    assert shown.model_dump() == config.load("paper-fig15")[0].model_dump()
    assert "K1" in r.stdout and "encoder_cpr" in r.stdout  # every key, defaults included
    path = Path(r.stdout.splitlines()[0].removeprefix("# ").split(",")[0])
    assert path.read_text() == (resources.files("hil") / "scenarios" / "paper-fig15.yaml").read_text()


def test_the_config_reference_is_generated_and_names_every_key():
    """docs/config.md is `hil config --reference` as committed, and every key the schema has
    (pydantic's own JSON schema, a route apart from the generator's) is in it, with a meaning."""
    from pathlib import Path

    ref = (Path(__file__).resolve().parents[1] / "docs" / "config.md").read_text()
    assert ref == config.reference(), "docs/config.md is stale: regenerate it with `hil config --reference`"
    schema = config.Config.model_json_schema()
    keys = set(schema["properties"]) | {k for d in schema["$defs"].values() for k in d.get("properties", {})}
    rows = [ln for ln in ref.splitlines() if ln.startswith("| `")]
    named = {r.split("`")[1].rsplit(".", 1)[-1].removesuffix("[]") for r in rows}
    assert keys <= named, keys - named
    assert all(not r.rstrip().endswith("|  |") for r in rows), [r for r in rows if r.rstrip().endswith("|  |")]
