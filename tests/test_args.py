"""Every scenario flag reaches the configuration (a flag that maps nowhere is a silent bug)."""

import argparse

from sbip.cli.args import add_common_args, config_from_args, overrides_from_args


def parse(*argv):
    p = argparse.ArgumentParser()
    add_common_args(p)
    return p.parse_args(list(argv))


def test_each_scenario_flag_lands_in_the_config():
    args = parse(
        "--robot",
        "solo12",
        "--kp",
        "900",
        "--kd",
        "9",
        "--mu",
        "0.8",
        "--incline-deg",
        "5",
        "--planner",
        "rigid",
        "--wbc",
        "rigid",
        "--vx",
        "0.1",
        "--vy",
        "0.02",
        "--yaw-rate",
        "0.1",
        "--ramp-step",
        "0.1",
        "--ramp-period",
        "5",
        "--start-time",
        "0.3",
        "--mode",
        "realtime",
        "--duration",
        "3",
        "--control-hz",
        "400",
        "--mpc-hz",
        "100",
        "--physics-hz",
        "2000",
        "--seed",
        "7",
        "--noise",
        "--stop-on-fall",
        "--initial-joint-std",
        "0.02",
        "--namespace",
        "a/b",
        "--base-port",
        "9000",
    )
    cfg = config_from_args(args)
    assert cfg["robot"]["name"] == "solo12"
    assert (cfg["terrain"]["kp"], cfg["terrain"]["kd"], cfg["terrain"]["mu"]) == (900, 9, 0.8)
    assert cfg["terrain"]["incline_deg"] == 5
    assert (cfg["planner"]["kind"], cfg["wbc"]["kind"]) == ("rigid", "rigid")
    c = cfg["command"]
    assert (c["vx"], c["vy"], c["yaw_rate"], c["ramp_step"], c["ramp_period"], c["start_time"]) == (
        0.1,
        0.02,
        0.1,
        0.1,
        5,
        0.3,
    )
    assert (cfg["mode"], cfg["duration"]) == ("realtime", 3)
    assert cfg["rates"] == {**cfg["rates"], "control_hz": 400, "mpc_hz": 100, "physics_hz": 2000}
    s = cfg["sim"]
    assert (s["seed"], s["noise"], s["stop_on_fall"], s["initial_joint_std"]) == (
        7,
        True,
        True,
        0.02,
    )
    assert (cfg["bus"]["namespace"], cfg["bus"]["base_port"]) == ("a/b", 9000)


def test_every_flag_of_the_scenario_group_is_mapped():
    p = argparse.ArgumentParser()
    add_common_args(p)
    group = next(g for g in p._action_groups if g.title == "scenario")
    dests = {a.dest for a in group._group_actions} - {"robot", "terrain", "config"}
    for dest in sorted(dests):
        args = p.parse_args([])
        setattr(args, dest, 1)
        leaves = [(k, v) for k, v in overrides_from_args(args).items()]
        assert len(leaves) == 1, f"--{dest.replace('_', '-')} maps to {leaves}"
