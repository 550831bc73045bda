"""The paper's experiments as runs: which scenarios, controller combinations and seeds.

Definitions (``../shared/paper/parameters.md``):
- ``table3``: ANYmal C and SOLO12, rigid and soft terrain, SC+SP vs RC+RP, 0.15 m/s, 10 s.
- ``fig8``: ANYmal C, terrains (1750, 75) and (1750, 150), the four combinations, 0.2 m/s.
- ``table4``: ANYmal C, (2000, 100) and (1500, 75), SC+SP vs RC+RP, the command rises by
  0.1 m/s every 10 s from 0 until the base touches the terrain.
- ``table5``: SOLO12 on foam (1000 N/m) inclined 0, 5, 10 deg, SC+SP vs RC+RP, 0.1 m/s.

Every experiment runs two baselines: RC+RP, whose RP plans on the undeformed initial plane
(the paper's literal baseline), and RC+RPcp, whose RP plans on the contact plane under the
last stance feet (``sbip.experiments.summary`` compares against the stronger of the two).
Runs of one configuration differ only by their seed, which seeds a perturbation of the
initial joint angles (``sim.initial_joint_std``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Runs of one configuration differ by their seed through the initial joint angles (std
# [rad]), as a robot put down by hand; sensor noise (--noise) stays off: see RESULTS.md.
INITIAL_JOINT_STD = 0.03
COMBOS = {
    "RC+RP": ("rigid", "rigid"),
    "RC+RPcp": ("rigid", "rigid"),
    "SC+RP": ("soft", "rigid"),
    "RC+SP": ("rigid", "soft"),
    "SC+SP": ("soft", "soft"),
}
# What each run is scored on (sbip.analysis.kpi_mcap), averaged per configuration.
KPIS = (
    "h_rmse",
    "l_rmse",
    "slip",
    "slip_per_m",
    "cot_paper",
    "cot_tau2",
    "cot_mech",
    "distance",
    "mean_speed",
    "fell",
    "fall_time",
    "cmd_speed_at_fall",
)
# Per-run fields kept beside the KPIs (not averaged).
RUN_FIELDS = (*KPIS, "fall_source")
# The baselines, the paper's literal one first (it wins ties), and the flags that make them.
BASELINES = ("RC+RP", "RC+RPcp")
COMBO_FLAGS = {"RC+RPcp": ("--rigid-ground", "stance_feet")}


@dataclass(frozen=True)
class RunSpec:
    """One run: the scenario, the controller combination and the seed."""

    experiment: str
    robot: str
    terrain: str
    combo: str
    seed: int
    vx: float
    duration: float
    incline_deg: float = 0.0
    ramp_step: float = 0.0
    ramp_period: float = 10.0
    extra: tuple[str, ...] = field(default=())

    @property
    def name(self) -> str:
        inc = f"-inc{self.incline_deg:g}" if self.incline_deg else ""
        return f"{self.robot}-{self.terrain}{inc}-{self.combo.replace('+', '')}-s{self.seed}"

    def flags(self) -> list[str]:
        wbc, planner = COMBOS[self.combo]
        out = [
            "--robot",
            self.robot,
            "--terrain",
            self.terrain,
            "--wbc",
            wbc,
            "--planner",
            planner,
            "--vx",
            str(self.vx),
            "--duration",
            str(self.duration),
            "--seed",
            str(self.seed),
            "--initial-joint-std",
            str(INITIAL_JOINT_STD),
            "--incline-deg",
            str(self.incline_deg),
        ]
        if self.ramp_step:
            out += [
                "--ramp-step",
                str(self.ramp_step),
                "--ramp-period",
                str(self.ramp_period),
                "--stop-on-fall",
            ]
        return out + list(COMBO_FLAGS.get(self.combo, ())) + list(self.extra)


def plan_runs(name: str, runs: int, duration: float | None = None) -> list[RunSpec]:
    """Every run of experiment ``name``."""
    seeds = range(runs)
    specs: list[RunSpec] = []
    if name == "table3":
        for robot, terrains in (
            ("anymal_c", ("rigid", "soft_anymal")),
            ("solo12", ("rigid", "soft_solo")),
        ):
            for terrain in terrains:
                for combo in (*BASELINES, "SC+SP"):
                    specs += [
                        RunSpec(name, robot, terrain, combo, s, 0.15, duration or 10.0)
                        for s in seeds
                    ]
    elif name == "fig8":
        for terrain in ("fig8_t1", "fig8_t2"):
            for combo in COMBOS:
                specs += [
                    RunSpec(name, "anymal_c", terrain, combo, s, 0.2, duration or 10.0)
                    for s in seeds
                ]
    elif name == "table4":
        for terrain in ("soft_anymal", "table4_t2"):
            for combo in (*BASELINES, "SC+SP"):
                # Command 0 for the first 10 s, then +0.1 m/s every 10 s (up to 1.2 m/s).
                specs += [
                    RunSpec(
                        name,
                        "anymal_c",
                        terrain,
                        combo,
                        s,
                        0.0,
                        duration or 130.0,
                        ramp_step=0.1,
                        ramp_period=10.0,
                        extra=("--start-time", "0.0"),
                    )
                    for s in seeds
                ]
    elif name == "table5":
        for incline in (0.0, 5.0, 10.0):
            for combo in (*BASELINES, "SC+SP"):
                specs += [
                    RunSpec(
                        name, "solo12", "foam", combo, s, 0.1, duration or 10.0, incline_deg=incline
                    )
                    for s in seeds
                ]
    else:
        raise ValueError(f"unknown experiment {name!r}; known: table3, fig8, table4, table5")
    return specs
