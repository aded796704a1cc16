"""The seed ranges, named once: settings are chosen on tuning seeds, figures are reported on
evaluation seeds, and held-out tool variants are drawn from seeds of their own.

Why by construction: a setting chosen on the trials that then report it flatters it (a
reviewer's first question). Every script that chooses a setting takes its seeds through
:func:`tuning_seeds`, which refuses any other; ``experiment`` takes its trial seeds through
:func:`evaluation_seeds` and writes the range into its JSON (:func:`describe`). The ranges are
disjoint, and each is far larger than any study needs.

Tuning seeds start at 10000 because every study before this split ran on 10000 + k: those
seeds are tuning seeds now, whatever they were called then. Evaluation seeds start at 50000,
where no script had run.
"""

from __future__ import annotations

from typing import Any

#: Trials a setting is chosen on (the studies in lab/studies/, tuning runs).
TUNING = range(10_000, 20_000)
#: Trials the pages report (``experiment``): no setting is ever chosen on them.
EVALUATION = range(50_000, 60_000)
#: Held-out tool variants (``experiment heldout``): the seed of each draw of a tool's parameters.
HELDOUT = range(90_000, 100_000)
#: Search recordings (the models' data): ``1000 * seed + episode`` (+500 during the task motion).
SEARCH = range(0, 10_000)
#: Seeds a run may use per ``--seed`` step: ``first + 100 * seed + k``.
PER_SEED = 100

RANGES = {"tuning": TUNING, "evaluation": EVALUATION, "heldout": HELDOUT}
#: The largest ``--seed`` whose search recordings stay in :data:`SEARCH`.
MAX_SEARCH_SEED = SEARCH.stop // 1000 - 1


class SeedRangeError(ValueError):
    """A seed from the wrong range: the message names the range it is in and the one wanted."""


def range_of(seed: int) -> str | None:
    """``"tuning"``, ``"evaluation"``, ``"heldout"``, or None (a seed of no named range)."""
    for name, r in RANGES.items():
        if seed in r:
            return name
    return None


def _take(name: str, first: int, count: int) -> list[int]:
    r = RANGES[name]
    if count < 0:
        raise SeedRangeError(f"a negative number of seeds ({count})")
    seeds = list(range(first, first + count))
    bad = [s for s in seeds if s not in r]
    if bad:
        where = range_of(bad[0])
        what = f"an {where} seed" if where in ("evaluation",) else (f"a {where} seed" if where else "in no named range")
        raise SeedRangeError(
            f"seed {bad[0]} is {what} ({_span(RANGES[where]) if where else 'none'}); "
            f"{'settings are chosen on' if name == 'tuning' else 'this run takes'} {name} seeds only: "
            f"{_span(r)} (grasp_stabilizer.lab.seeds)"
        )
    return seeds


def _span(r: range) -> str:
    return f"{r.start}-{r.stop - 1}"


def tuning_seeds(count: int, first: int = TUNING.start) -> list[int]:
    """``count`` tuning seeds from ``first``; :class:`SeedRangeError` for any seed outside the range."""
    return _take("tuning", first, count)


def trial_seeds(name: str, count: int, seed: int = 0) -> list[int]:
    """The trial seeds of a run with ``--seed seed`` in range ``name`` (tuning or evaluation):
    ``first + 100 * seed + k``."""
    if count > PER_SEED:
        raise SeedRangeError(f"at most {PER_SEED} trials per --seed, got {count}")
    return _take(name, RANGES[name].start + PER_SEED * seed, count)


def evaluation_seeds(count: int, seed: int = 0) -> list[int]:
    """The trial seeds of a reported run with ``--seed seed``: ``EVALUATION.start + 100 * seed + k``."""
    if count > PER_SEED:
        raise SeedRangeError(f"at most {PER_SEED} trials per --seed, got {count}")
    return _take("evaluation", EVALUATION.start + PER_SEED * seed, count)


def heldout_seeds(count: int, seed: int = 0) -> list[int]:
    """The draw seeds of ``experiment heldout --seed seed``: ``HELDOUT.start + 100 * seed + k``."""
    if count > PER_SEED:
        raise SeedRangeError(f"at most {PER_SEED} draws per --seed, got {count}")
    return _take("heldout", HELDOUT.start + PER_SEED * seed, count)


def refuse_reported(first: int, stop: int, what: str) -> None:
    """A study's recordings on seeds ``first`` to ``stop - 1``: :class:`SeedRangeError` if any is
    an evaluation or held-out seed (a setting chosen on data the pages report)."""
    for name in ("evaluation", "heldout"):
        r = RANGES[name]
        if first < r.stop and stop > r.start:
            raise SeedRangeError(
                f"{what} would use seeds {first}-{stop - 1}, which reach the {name} seeds ({_span(r)}); "
                f"settings are chosen on tuning seeds only: {_span(TUNING)} or the search seeds {_span(SEARCH)}"
            )


def describe(name: str, seeds: list[int]) -> dict[str, Any]:
    """What a results file says of its seeds: the range's name and bounds, and the seeds used."""
    r = RANGES[name]
    return {"range": name, "range_first": r.start, "range_last": r.stop - 1, "seeds": list(seeds)}
