"""A Monte Carlo sweep as data: its settings, its runs' masses and initial disturbances, its iLQR settings.

Run j of mass m starts from the scenario's initial state (Table 4 for
"hover") plus independent uniform offsets drawn from a NumPy generator
seeded with (seed, m in g, j), so a run's disturbance depends on nothing
else (not on the mass grid, the chunking or the device count).

Modes:
- "robust" (default: the one nominal design the paper describes): one iLQR design for the
  nominal payload (300 kg) from the nominal initial state; every run drives a
  plant with its own payload mass and initial disturbance with that design's
  feedback law u = u* + K (x - x*).
- "redesign": every run re-solves the iLQR for its own mass and initial state,
  then flies its own law; by default each solve starts from its mass's
  per-mass design (`redesign_init` "design"), and a mass above the hover
  limit is not solved: its runs fly the nearest feasible design.
- "per-mass": one iLQR design per payload mass from the nominal initial state,
  solved in mass order by continuation (`permass`); the runs of a mass fly
  that mass's design as the robust mode flies its one design.

`VerdictThresholds` holds the thresholds of the verdict rules (`tables.RULES`);
`batch` evaluates the runs, `run.run_sweep` runs a whole sweep.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ...control import ilqr
from ...model.params import DEG, Params
from ...model.uncertainty import PlantUncertainty, uncertainty_to_dict
from ...validation import check_count, horizon_steps
from .. import scenarios
from .controllers import check_controllers, design_laws

MODES = ("robust", "redesign", "per-mass")
REDESIGN_INITS = ("design", "lqr", "hover")
PAPER_MASSES = tuple(float(m) for m in range(200, 541, 10))  # 35 conditions, kg


@dataclasses.dataclass(frozen=True)
class VerdictThresholds:
    """The thresholds of the verdict rules (`tables.RULES`), per run. Units: m, deg, fraction.

    Verdicts are made from the stored per-run metrics, so these stay out of
    the settings hash (`SweepConfig.hashed_settings`): a new threshold
    re-classifies stored runs without rerunning them.
    - unstable: a non-finite state (`diverged`), or |eps|, |theta_i| or
      |eta_i| above `unstable_angle_deg` (90: tumbled) at any time, or a
      terminal position error above `unstable_position_error_m` (20 m: the
      load is lost; the Table 4 start is 11.2 m from the command);
    - marginally stable: not unstable, and a thrust at P_max for more than
      `marginal_saturation_fraction` (5 %) of the samples of the last
      `SweepConfig.marginal_window_s` (10 s), or an angle above
      `marginal_angle_deg` (60) at some time, or a terminal position error
      above `marginal_position_error_m` (default inf: off);
    - offset: none of the above, but the run ends farther than
      `settled_position_error_m` (0.5 m) from its command or with |theta1|
      above `settled_angle_error_deg` (2 deg);
    - stable: settled within both.
    A mass's verdict is its worst run's.
    A run whose cable tension falls below `slack_tension_N` (0 N: a cable
    would have to push) at some sample is "model invalid" (rule `slack`):
    the rigid-cable model does not hold for it, whatever else it did.
    """

    unstable_position_error_m: float = 20.0
    unstable_angle_deg: float = 90.0
    marginal_angle_deg: float = 60.0
    marginal_position_error_m: float = math.inf
    marginal_saturation_fraction: float = 0.05
    settled_position_error_m: float = 0.5
    settled_angle_error_deg: float = 2.0
    slack_tension_N: float = 0.0

    def __post_init__(self):
        if not self.marginal_saturation_fraction >= 0:
            raise ValueError(f"marginal_saturation_fraction = {self.marginal_saturation_fraction!r} must be "
                             ">= 0")
        if not math.isfinite(self.slack_tension_N):
            raise ValueError(f"slack_tension_N = {self.slack_tension_N!r} must be finite")
        for name, value in dataclasses.asdict(self).items():
            if name not in ("marginal_saturation_fraction", "slack_tension_N") and not value > 0:
                raise ValueError(f"{name} = {value!r} must be > 0")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A Monte Carlo sweep as data. Units: kg, m, deg, s.

    Disturbances (the paper gives no distribution): independent uniform
    offsets on the scenario's initial state, +-`position_disturbance_m` on
    x_s, y_s, +-`angle_disturbance_deg` on eps, theta1, theta2, eta1, eta2,
    +-`velocity_disturbance_m_s` on the load velocity and
    +-`angular_rate_disturbance_deg_s` on the five angle rates.

    Verdicts: `verdict` holds the rules' thresholds (`VerdictThresholds`,
    left out of the settings hash); `marginal_window_s` (s) is the last
    window of the saturation metric, measured inside the batch, so it is
    hashed. `tables.RULES` names each rule.

    Attributes (others): `mode` one of `MODES`; `nominal_mass` the robust
    design's payload; `design_init` the initial guess of the robust design
    and of the per-mass mode's first design ("lqr", "hover", "zero");
    `redesign_init` the per-run guess: "design" (default) the law of the
    run's mass's per-mass design (`permass.solve_designs`, solved first):
    its controls, states and gains, rolled out from the run's own start;
    "lqr" (the paper's strategy, a cold start) or "hover" (cheaper, but from
    Table 4 the constant hover thrust tumbles within 4 s and some solves
    then stall); `max_iterations` the iLQR's cap, `tolerance` the stopping
    tolerance of the designs (robust, per-mass, and the redesign mode's
    warm starts), `redesign_tolerance` that of the redesign mode's per-run
    solves (docs/montecarlo.md, "Stopping tolerance", has the measurements
    behind its default); `design_chains` 1 or 2: the per-mass designs as
    one continuation chain from the lightest mass up, or (2, default) as
    two chains from one seed, the middle feasible mass solved from
    `design_init`, one chain down and one up, each on its own device when
    there are two (`permass.chain_plan`); `chunk_size` runs per chunk
    (one compiled batch, one file); `redesign_batch_size` the redesign
    solves vmapped together on each device (`lax.map` with that batch size:
    1, the default, solves one after another, fastest on CPU, where a
    vmapped batch of solves runs every member to the slowest one's
    iterations, 1.5x slower at batch 700 than one by one, docs/performance.md;
    raise it on a GPU); `params` the plant apart from m3.
    Plants: `uncertainty` (a `PlantUncertainty`, default none: every run
    flies `params` with its payload, no wind, exact sensors) is drawn per
    run from `run_key(seed, mass, run)`, so a run's plant, wind and noise
    depend on nothing else; `controllers` (names in `controllers.CONTROLLERS`,
    default the iLQR law only) all fly each run's draw.
    """

    masses: tuple[float, ...] = PAPER_MASSES
    runs_per_mass: int = 20
    seed: int = 0
    scenario: str = "hover"
    duration: float = scenarios.DEFAULT_DURATION
    ts: float = scenarios.DEFAULT_TS
    integrator: str = "rk4"
    mode: str = "robust"
    nominal_mass: float = 300.0
    design_init: str = "lqr"
    redesign_init: str = "design"
    redesign_batch_size: int = 1
    max_iterations: int = 100
    tolerance: float = 1e-6
    redesign_tolerance: float = 1e-8
    design_chains: int = 2
    gauss_newton: bool = False  # designs by the paper's Gauss-Newton iLQR and Step 5 stop (see ILQRConfig)
    chunk_size: int = 100
    position_disturbance_m: float = 0.5
    angle_disturbance_deg: float = 2.0
    velocity_disturbance_m_s: float = 0.0
    angular_rate_disturbance_deg_s: float = 0.0
    marginal_window_s: float = 10.0
    verdict: VerdictThresholds = VerdictThresholds()
    params: Params = Params()
    uncertainty: PlantUncertainty = dataclasses.field(default_factory=PlantUncertainty)
    controllers: tuple[str, ...] = ("ilqr",)

    def __post_init__(self):
        object.__setattr__(self, "masses", tuple(float(m) for m in self.masses))
        object.__setattr__(self, "controllers", check_controllers(self.controllers))
        if not isinstance(self.uncertainty, PlantUncertainty):
            raise ValueError(f"uncertainty = {self.uncertainty!r} must be a PlantUncertainty")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is unknown: use one of {MODES}")
        if self.scenario not in scenarios.SCENARIOS:
            raise ValueError(f"scenario {self.scenario!r} is unknown: use one of {scenarios.SCENARIOS}")
        if self.redesign_init not in REDESIGN_INITS:
            raise ValueError(f"redesign_init {self.redesign_init!r} is unknown: use one of {REDESIGN_INITS}")
        if self.design_chains not in (1, 2):
            raise ValueError(f"design_chains = {self.design_chains!r} must be 1 or 2")
        if not self.masses or any(not 0 < m < math.inf for m in self.masses):
            raise ValueError(f"masses = {self.masses!r} must be a non-empty list of finite positive kg")
        if len(set(self.masses)) < len(self.masses):  # a repeated mass's runs would repeat their draws
            repeated = next(m for i, m in enumerate(self.masses) if m in self.masses[:i])
            raise ValueError(f"masses = {self.masses!r} repeat {repeated:g} kg: give each mass once")
        for name in ("runs_per_mass", "chunk_size", "max_iterations", "redesign_batch_size"):
            check_count(name, getattr(self, name))
        horizon_steps(self.duration, self.ts)
        for name in ("marginal_window_s", "nominal_mass", "tolerance", "redesign_tolerance"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be finite and > 0")
        for name in ("position_disturbance_m", "angle_disturbance_deg", "velocity_disturbance_m_s",
                     "angular_rate_disturbance_deg_s"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be finite and >= 0")

    @property
    def steps(self) -> int:
        return horizon_steps(self.duration, self.ts)

    @property
    def num_runs(self) -> int:
        return len(self.masses) * self.runs_per_mass

    def hashed_settings(self) -> dict:
        """The settings that shape the per-run results, as plain data: all but `verdict` (what is hashed).

        `uncertainty` is written in the file format (`uncertainty_to_dict`).
        """
        settings = dataclasses.asdict(self) | {"masses": list(self.masses), "steps": self.steps,
                                               "uncertainty": uncertainty_to_dict(self.uncertainty),
                                               "controllers": list(self.controllers)}
        del settings["verdict"]
        return settings

    def design_settings(self) -> dict:
        """The settings that shape the sweep's designs, as plain data: sweeps that agree on them fly
        the same designs (a design file's `design_hash`, `run.run_sweep`'s `design_source`).

        Robust mode: the one nominal design; per-mass and redesign modes: the
        per-mass designs. The plants' uncertainty, the runs, their starts and
        the controllers shape no design.
        """
        settings = self.hashed_settings()
        shared = ("scenario", "duration", "ts", "steps", "integrator", "design_init", "max_iterations",
                  "tolerance", "gauss_newton", "params")
        if self.mode == "robust":
            designs = {"designs": "nominal", "nominal_mass": self.nominal_mass}
        else:
            designs = {"designs": "per-mass", "masses": sorted(self.masses),
                       "design_chains": self.design_chains}
        return designs | {k: settings[k] for k in shared}

    def to_dict(self) -> dict:
        """Every setting as plain data, flat (montecarlo.json's "settings"): the thresholds after the rest."""
        return self.hashed_settings() | dataclasses.asdict(self.verdict)

    def solver(self, devices=(), tolerance=None) -> ilqr.ILQRConfig:
        """The iLQR settings of the sweep's designs; `devices`: the mesh a redesign solve runs on.

        `tolerance` defaults to `tolerance` (the designs'); the redesign
        mode's per-run solves pass `redesign_tolerance`. `gauss_newton`
        selects `ILQRConfig.gauss_newton`.

        On several CPU devices each solve has one core, where 256-step chunks
        linearise fastest (`ILQRConfig.linearize_chunk`; measured:
        four redesign runs at N = 5000 on two devices took 3.6-4.2 s with 256
        against 4.0-4.7 s with the default 1024).
        """
        one_core_each = len(devices) > 1 and all(d.platform == "cpu" for d in devices)
        preset = ilqr.ILQRConfig.gauss_newton if self.gauss_newton else ilqr.ILQRConfig
        return preset(ts=self.ts, integrator=self.integrator, max_iterations=self.max_iterations,
                      tolerance=self.tolerance if tolerance is None else tolerance,
                      linearize_chunk=256 if one_core_each else ilqr.ILQRConfig.linearize_chunk)


def run_masses(config: SweepConfig) -> np.ndarray:
    """Payload mass of every run (num_runs,), kg: run i has mass masses[i // runs_per_mass]."""
    return np.repeat(np.asarray(config.masses), config.runs_per_mass)


def disturbance_half_widths(config: SweepConfig) -> np.ndarray:
    """Half-widths (14,) of the uniform initial-state offsets, SI units (m, rad, m/s, rad/s)."""
    p, a = config.position_disturbance_m, config.angle_disturbance_deg * DEG
    v, w = config.velocity_disturbance_m_s, config.angular_rate_disturbance_deg_s * DEG
    return np.array([p, p, a, a, a, a, a, v, v, w, w, w, w, w])


def initial_states(config: SweepConfig) -> np.ndarray:
    """Initial state of every run (num_runs, 14): the scenario's plus a uniform offset."""
    nominal = np.asarray(run_problem(config, config.params).initial_state, dtype=float)
    widths = disturbance_half_widths(config)
    rows = []
    for i, mass in enumerate(run_masses(config)):
        rng = np.random.default_rng([config.seed, int(round(mass * 1000)), i % config.runs_per_mass])
        rows.append(nominal + widths * rng.uniform(-1.0, 1.0, nominal.size))
    return np.stack(rows)


def run_problem(config: SweepConfig, params: Params, initial_state=None, dtype=None) -> ilqr.ILQRProblem:
    """The iLQR problem of a run: the sweep's scenario and horizon with these parameters and start.

    `initial_state` (14,) defaults to the scenario's; `dtype` to that of `initial_state` (or JAX's default).
    """
    return scenarios.scenario_problem(config.scenario, duration=config.duration, ts=config.ts, params=params,
                                      initial_state=initial_state, dtype=dtype)


def design_nominal(config: SweepConfig, dtype=None, memory_limit_gb=None) -> ilqr.ILQRSolution:
    """The robust mode's single iLQR design: nominal payload, nominal initial state (memory limit in GB)."""
    problem = run_problem(config, config.params.replace(m3=config.nominal_mass), dtype=dtype)
    solver = config.solver()
    return ilqr.solve(problem, ilqr.initial_guess(problem, config.design_init, solver), solver,
                      memory_limit_gb=memory_limit_gb)



def design_controllers(config: SweepConfig, dtype=None) -> tuple:
    """The law data of each of `config.controllers` (`controllers.design_laws`), at the nominal payload."""
    problem = run_problem(config, config.params.replace(m3=config.nominal_mass), dtype=dtype)
    return design_laws(config.controllers, problem, config.solver())
