"""The real data bundled with evfleet, in `common/model/data/` (provenance: its README.md)."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).parent / "data"
TMY3_EPW = DATA_DIR / "USA_CA_San.Diego-Brown.Field.Muni.AP.722904_TMY3.epw"  # San Diego typical solar year
CALTECH_SESSIONS = DATA_DIR / "acn_caltech_2020-02-01_2020-05-31.csv.gz"  # ACN-Data, Caltech garage
CALTECH_SESSIONS_2019 = DATA_DIR / "acn_caltech_2019-05-01_2019-08-31.csv.gz"  # the same garage, summer 2019 (tuning)
