"""Results on disk: one Parquet part file per finished batch, and resume.

Layout of an output directory::

    cohort.json           the validated cohort (fingerprint: resume refuses another cohort)
    results/part-*.parquet   one file per finished batch, written atomically
    results.parquet       all rows sorted by patient_id (written at the end of a run)
    summary.json, report.md, *.png

Each part file is written to a temporary name, fsync'd and renamed, so a
crash or Ctrl-C leaves only complete files: ``results/`` is always a readable
Parquet dataset (``pandas.read_parquet(out / "results")``) and a rerun skips
every patient id found there.
"""

from __future__ import annotations

import json
import os
import uuid
import warnings
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from preterm_lung_sim.model.params import ParameterError

from .spec import CohortSpec

_TYPES: dict[str, pa.DataType] = {
    "patient_id": pa.int64(), "arm": pa.string(), "sample_index": pa.int64(),
    "status": pa.string(), "message": pa.string(), "failed": pa.bool_(),
    "censored": pa.bool_(), "ttf_s": pa.float64(), "observed_s": pa.float64(),
    "horizon_s": pa.float64(), "breaths": pa.int64(), "cpap_start_s": pa.float64(),
    "vt_start_ml": pa.float64(), "eelv_start_ml": pa.float64(), "vt_end_ml": pa.float64(),
    "eelv_end_ml": pa.float64(), "wall_s": pa.float64(), "cpu_s": pa.float64(),
    "worker": pa.string(),
}
PARTS = "results"


def schema(parameter_names: list[str], types: dict[str, pa.DataType] | None = None,
           ) -> pa.Schema:
    """Arrow schema of a result row: outcome columns (``types``, default the cohort's),
    then the sampled parameters."""
    return pa.schema([*(pa.field(k, t) for k, t in (types or _TYPES).items()),
                      *(pa.field(n, pa.float64()) for n in parameter_names)])


def prepare_output(out: Path, spec: CohortSpec) -> None:
    """Create ``out`` or check that it holds this same cohort (resume)."""
    meta = out / "cohort.json"
    if meta.exists():
        try:
            previous = json.loads(meta.read_text())
        except (OSError, ValueError) as exc:
            raise ParameterError(f"{meta}: unreadable ({exc}); use another --out") from None
        if previous.get("fingerprint") != spec.fingerprint():
            raise ParameterError(
                f"--out {out} holds a different cohort (fingerprint "
                f"{previous.get('fingerprint')} != {spec.fingerprint()}: file, seed, "
                "sampler, patients, arms, distributions or an arm's model parameters "
                "changed); use another --out")
        return
    if out.exists() and any(out.iterdir()):
        raise ParameterError(f"--out {out} exists, is not empty and holds no cohort.json; "
                             "use an empty or new directory")
    try:
        (out / PARTS).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ParameterError(f"--out {out}: cannot create ({exc.strerror or exc})") from None
    tmp = meta.with_suffix(".tmp")
    tmp.write_text(json.dumps({"fingerprint": spec.fingerprint(), "source": spec.source,
                               "cohort": spec.as_dict()}, indent=2, allow_nan=False))
    os.replace(tmp, meta)


def write_part(out: Path, columns: dict[str, list[Any]], parameter_names: list[str],
               types: dict[str, pa.DataType] | None = None) -> Path:
    """Write one finished batch atomically; return the part file."""
    table_schema = schema(parameter_names, types)
    table = pa.table({k: columns[k] for k in table_schema.names}, schema=table_schema)
    first = min(columns["patient_id"])
    parts = out / PARTS
    parts.mkdir(parents=True, exist_ok=True)
    final = parts / f"part-{first:010d}-{uuid.uuid4().hex[:8]}.parquet"
    tmp = parts / f".{final.name}.tmp"
    with open(tmp, "wb") as fh:
        pq.write_table(table, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    return final


def _part_files(out: Path) -> list[Path]:
    return sorted((out / PARTS).glob("part-*.parquet"))


def done_ids(out: Path) -> set[int]:
    """Patient ids with a row in ``out`` (unreadable part files are skipped and rerun)."""
    ids: set[int] = set()
    for path in _part_files(out):
        try:
            ids.update(pq.read_table(path, columns=["patient_id"])["patient_id"].to_pylist())
        except (OSError, pa.ArrowException) as exc:
            warnings.warn(f"skipping unreadable part {path}: {exc}", stacklevel=2)
    return ids


def read_results(out: Path) -> pd.DataFrame:
    """Every row found in ``out``, one per patient id, sorted by patient_id."""
    tables = []
    for path in _part_files(out):
        try:
            tables.append(pq.read_table(path))
        except (OSError, pa.ArrowException) as exc:
            warnings.warn(f"skipping unreadable part {path}: {exc}", stacklevel=2)
    if not tables:
        return pd.DataFrame(columns=list(_TYPES))
    frame = pa.concat_tables(tables).to_pandas()
    frame = frame.drop_duplicates("patient_id").sort_values("patient_id")
    return frame.reset_index(drop=True)


def write_combined(out: Path, frame: pd.DataFrame) -> Path:
    """``results.parquet``: all rows in one file (atomic)."""
    final = out / "results.parquet"
    tmp = out / ".results.parquet.tmp"
    frame.to_parquet(tmp, index=False)
    os.replace(tmp, final)
    return final
