"""Every episode seed the trainer and the evaluation use, from one place.

Three disjoint ranges, so that no episode that trained a policy or chose it
also judges it:

- training episodes: below 10 000 (`train_seed`);
- selection (the archive's racing and the baselines' final re-evaluation):
  20 000 - 20 099, the same seeds for every candidate (common random numbers).
  The racing and the pymoo baselines' re-evaluation use its first 10
  (`RACING_SEEDS`); APO-MORL's certification (training.certify) uses
  20 010 - 20 039 (`CERTIFICATION_SEEDS`), held out from the racing: the
  estimate an entry stores comes from episodes that did not choose it;
- the certification's reference block: 75 000 - 75 199 (`REFERENCE_SEEDS`), on
  which only the scripted set point runs, for its long-run mean (the control
  variate of training.certify);
- test (the comparison and the calibration check): 61 000 and up, never used
  for anything else. Retired rather than reused: 10 000 - 19 999 (the first
  comparison's test seeds), 60 000 - 60 099 (the interim comparison of
  2026-12-24, whose one collision was traced), 70 000 - 70 099, 71 000 - 71 099
  and 72 000 - 72 099 (calibration checks whose collisions were traced),
  73 000 - 73 099 (one whose calibration misses were) and 74 000 - 74 099 (the
  one on which the certification's control variate was chosen).
"""

from __future__ import annotations

from typing import Final

TRAIN_LIMIT: Final = 10_000
SELECTION_SEEDS: Final = tuple(range(20_000, 20_100))
#: The racing's seeds at the default 10 selection episodes (ApoMorlConfig.archive_episodes).
RACING_SEEDS: Final = SELECTION_SEEDS[:10]
#: Held-out seeds of the certification after the race: inside the selection band, after the
#: racing's. All 30 give an entry's stored estimate and screen it for collisions.
CERTIFICATION_SEEDS: Final = tuple(range(20_010, 20_040))
#: Of those, the episodes behind each certified entry's stored estimate: all of them.
#: Every entry runs the same seeds, so a lucky or unlucky set shifts them all together;
#: 30 shrink that shared shift by sqrt(3) against 10 (docs/training.md).
CERTIFICATION_ESTIMATE: Final = 30
#: The scripted set point's reference block for the certification's control variate
#: (training.certify.ControlVariate): no policy is trained, chosen or judged on it.
REFERENCE_SEEDS: Final = tuple(range(75_000, 75_200))
#: The comparison's test seeds. 60 000 - 60 099 held them until 2026-12-25: a collision on
#: 60 007 was traced and fixed in the controller (docs/sim.md), so the block is retired.
TEST_SEEDS: Final = tuple(range(61_000, 61_100))
#: The default archive's calibration check: fresh seeds beyond the test range. The blocks
#: 70 000 - 70 099 (the assessments of 2026-12-19 and 12-20), 71 000 - 71 099 and
#: 72 000 - 72 099 (both 2026-12-23) had their collisions traced and fixed in the controller,
#: 73 000 - 73 099 (2026-12-24) its calibration misses traced to the export (set points
#: deployed 0.001 inside a bound), and on 74 000 - 74 099 (2026-12-24) the certification's
#: control variate was chosen: a clean run on them would no longer be fresh, so they are
#: retired, like the first comparison's test seeds.
CALIBRATION_SEEDS: Final = tuple(range(76_000, 76_100))


def train_seed(run_seed: int, index: int) -> int:
    """Seed of the index-th training episode (or rollout) of a run: spread, and below TRAIN_LIMIT."""
    return (run_seed * 7919 + index) % TRAIN_LIMIT
