"""APO-MORL configuration: one dataclass, a docstring under every field."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from training.preferences import A2Rule
from training.seeds import CERTIFICATION_ESTIMATE

Budget = Literal["smoke", "small", "full"]
#: training.evaluate.archive_grid's kinds.
ArchiveGrid = Literal["full", "coarse"]

#: Environment-step budgets (20 Hz control ticks) shared by every algorithm.
BUDGET_TICKS: dict[str, int] = {"smoke": 3_000, "small": 60_000, "full": 260_000}


@dataclass
class ApoMorlConfig:
    """Hyperparameters of APO-MORL (sources and choices in docs/training.md)."""

    episodes: int = 200
    """training episodes (the article's 200); a tick budget, when given, stops earlier."""
    max_ticks: int | None = None
    """optional cap on 20 Hz environment ticks (the comparison budget)."""
    setpoint_fraction: float = 0.5
    """share of the budget (ticks, or episodes) spent on the first stage: constant set points
    chosen by the prediction model (training.setpoints)."""
    setpoint_initial: int = 8
    """first-stage episodes before the model chooses: the scripted set point and a Latin hypercube."""
    setpoint_batch: int = 5
    """set points per later first-stage generation (one preference each; all on one seed)."""
    setpoint_kappa: float = 1.0
    """exploration of the first stage: w . mean + kappa * sd of the predicted scores."""
    setpoint_trust: float = 1.0
    """the set point each w starts RL from maximises w . mean - setpoint_trust * sd."""
    distill_steps: int = 1500
    """gradient steps fitting the actor's set-point part to the first stage's best set points."""
    critic_warmup: int = 2000
    """critic updates on the first stage's transitions before the actor moves."""
    gamma: float = 0.99
    """discount per decision."""
    tau: float = 0.005
    """soft target update rate."""
    lr: float = 3e-4
    """Adam learning rate for actor and critics."""
    batch_size: int = 64
    """minibatch size (the article's 64; it also gives 256)."""
    buffer_size: int = 100_000
    """prioritised replay capacity (transitions)."""
    per_alpha: float = 0.6
    """priority exponent."""
    per_beta0: float = 0.4
    """initial importance-sampling exponent, annealed to 1."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """actor layers (the article's 3 x 256)."""
    critic_trunk: tuple[int, ...] = (128, 128)
    """shared trunk of the six objective heads."""
    action_prior: Literal["scripted", "none"] = "scripted"
    """the actor starts at the scripted set point and is pulled back towards it (TD3+BC-style)."""
    prior_coef: float = 0.4
    """weight of the squared distance to the prior in the actor loss (Q term normalised to 1)."""
    twin_critics: bool = True
    """clipped double Q against overestimation."""
    policy_delay: int = 2
    """critic updates per actor update (TD3)."""
    target_noise: float = 0.2
    """target policy smoothing noise."""
    target_noise_clip: float = 0.5
    updates_per_decision: int = 1
    """gradient steps per learner decision (0.25 s of the cell)."""
    n_step: int = 16
    """rewards summed per replayed transition before bootstrapping (16 decisions = 4 s, one pick cycle)."""
    noise_start: float = 0.3
    """Gaussian exploration noise (action units) at the start of RL (the article's epsilon is 0.2;
    the RL stage starts from set points that are already good, and needs to try more)."""
    noise_end: float = 0.01
    """exploration noise at the end of the schedule."""
    noise_decay_fraction: float = 0.75
    """fraction of the run over which the noise decays linearly (150 of 200 episodes)."""
    noise_held: float = 0.75
    """share of the noise variance drawn once per episode (0: white noise per decision only)."""
    noise_sde: float = 0.5
    """share of that per-episode variance that is state-dependent (gSDE on the actor's features);
    the rest is a constant offset."""
    p_adaptive: float = 0.5
    """probability an episode uses the A2-adapted weights rather than a uniform draw."""
    a2: A2Rule = field(default_factory=A2Rule)
    """the preference adaptation rule."""
    grid: ArchiveGrid = "full"
    """the archive's grid preferences (training.evaluate.archive_grid): "full" (28) or "coarse"
    (7: the smoke budget's)."""
    archive_every: int = 20
    """RL episodes between archive rounds (and checkpoints)."""
    archive_round: int = 7
    """grid preferences at which the current actor is offered per round (rotating; all at the end)."""
    archive_episodes: int = 10
    """selection episodes behind every stored estimate (common seeds for all candidates)."""
    archive_screen: int = 3
    """selection episodes after which a candidate behind the incumbent drops out."""
    cell_check: int = 2048
    """validation preferences (training.evaluate.validation_preferences) over which a grid point's
    winner must be no worse than the scripted set point in its Voronoi cell (training.racing);
    0 turns the check off."""
    certify_episodes: int = 30
    """held-out episodes (CERTIFICATION_SEEDS) screening each archive policy for collisions after
    the race (training.certify); 0 turns the certification off."""
    certify_estimate: int = CERTIFICATION_ESTIMATE
    """of those, how many give each entry's stored mean and CI (all of them: docs/training.md)."""
    certify_reference: int = 200
    """episodes of the scripted set point on REFERENCE_SEEDS, the long-run mean of the
    certification's control variate (training.certify.ControlVariate); 0 stores plain means."""
    checkpoint_every: int = 20
    """episodes between checkpoints."""
    seed: int = 0
    """seed of everything random in the run."""
    torch_threads: int = 1
    """intra-op threads for torch (runs go in parallel processes)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
