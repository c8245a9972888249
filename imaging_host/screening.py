"""The screening verdict: mean muscle thickness against a published, sex-specific cut-off.

This is a screening indication, not a diagnosis: sarcopenia is defined by muscle mass *and*
strength or performance (EWGSOP2, AWGS); a low thickness says "refer for assessment".
Criteria are data (``imaging_host/data/screening_criteria.toml``), each with its citation.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from shared_schema.errors import ConfigError
from shared_schema.messages import Screening, ScreeningResult, Sex

DEFAULT_CRITERION = "hida2018_tmt"


@dataclass(frozen=True)
class Criterion:
    """One published cut-off pair (mm) with where it comes from."""

    key: str
    title: str
    citation: str
    male_cutoff_mm: float
    female_cutoff_mm: float
    population: str = ""

    def cutoff_mm(self, sex: Sex) -> float | None:
        """The cut-off for ``sex`` (mm), or None when the sex is unknown."""
        if sex is Sex.MALE:
            return self.male_cutoff_mm
        if sex is Sex.FEMALE:
            return self.female_cutoff_mm
        return None


def load_criteria(path: str | Path | None = None) -> dict[str, Criterion]:
    """All criteria of a TOML file (default: the shipped one), by key."""
    try:
        if path is None:
            text = resources.files("imaging_host").joinpath("data/screening_criteria.toml").read_text("utf-8")
        else:
            text = Path(path).read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read screening criteria {path or '(shipped)'}: {exc}") from exc
    out: dict[str, Criterion] = {}
    for key, table in data.items():
        try:
            out[key] = Criterion(key=key, title=str(table["title"]), citation=str(table["citation"]),
                                 male_cutoff_mm=float(table["male_cutoff_mm"]),
                                 female_cutoff_mm=float(table["female_cutoff_mm"]),
                                 population=str(table.get("population", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"screening criterion [{key}] is incomplete: {exc}") from exc
    return out


def screen(mean_thickness_mm: float | None, sex: Sex, criterion: Criterion) -> Screening:
    """Compare a mean thickness (mm) with the criterion's cut-off for ``sex``: the summary's screening line."""
    cutoff = criterion.cutoff_mm(sex)

    def verdict(cutoff_mm: float | None, result: ScreeningResult, text: str) -> Screening:
        return Screening(criterion=criterion.key, cutoff_mm=cutoff_mm, result=result, text=text,
                         citation=criterion.citation)

    if cutoff is None:
        return verdict(None, ScreeningResult.INDETERMINATE,
                       "Screening indeterminate: the subject's sex is needed for a sex-specific cut-off.")
    if mean_thickness_mm is None or not math.isfinite(mean_thickness_mm):
        return verdict(cutoff, ScreeningResult.INDETERMINATE,
                       "Screening indeterminate: no muscle thickness could be measured.")
    if mean_thickness_mm < cutoff:
        return verdict(cutoff, ScreeningResult.BELOW_CUTOFF,
                       f"Mean thickness {mean_thickness_mm:.1f} mm is below the {cutoff:.0f} mm cut-off "
                       f"({criterion.title}). Screening indication only, not a diagnosis: refer for assessment "
                       "of muscle strength and performance.")
    return verdict(cutoff, ScreeningResult.ABOVE_CUTOFF,
                   f"Mean thickness {mean_thickness_mm:.1f} mm is at or above the {cutoff:.0f} mm cut-off "
                   f"({criterion.title}). Screening indication only, not a diagnosis.")
