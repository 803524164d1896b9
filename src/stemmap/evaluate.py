"""Evaluation of a stem map against a reference tally (``stemmap evaluate``).

The steps follow the way TLS inventories are checked against field data:

1. **Read** the reference: a field tally (``plot, tree, x_m, y_m, dbh_cm, height_m``, one plot
   chosen with ``plot=``), a simulator ``truth_trees.csv``, or any CSV with an id, x/y and DBH.
2. **Align** (optional, for tallies in their own frame): a 2D rigid transform of the stem map
   onto the reference, by iterating *match → Kabsch* from the identity with a gate that shrinks
   from ``align_search_m`` to ``gate_m`` (an ICP on stem centres). It converges when the two maps
   are within roughly ``align_search_m`` of each other; it does not search for large rotations.
3. **Match** one-to-one within a gate: optimal assignment (Hungarian, ``linear_sum_assignment``)
   on cost = distance + ``dbh_weight_m_per_cm`` · |ΔDBH|, solved per connected group of gated
   candidate pairs; it first maximises the number of pairs, then minimises the total cost.
4. **Score**: detection (matched reference trees / reference trees), commission (unmatched
   detections / detections), DBH, position, height, crown-base and volume errors, and the
   per-tree table foresters publish.
5. **Reference slices** (the handheld-MLS reference method's statistics, for the trees.csv
   columns of :mod:`.stems.reference`): for each slice interval and for the chosen slice, over
   the matched trees with that DBH: mean and variance of the absolute error, mean and
   variance of the relative error (|error| / reference DBH, %), RMSE, and Pearson's
   correlation between the credibility and the absolute error (``slice_stats``).

Only reference trees with DBH ≥ ``min_dbh_cm`` (and, with ``max_distance_m``, within that
distance of a station) are *targets*; only detections passing the same filters are *counted*.
Matching uses all trees, so a 9.8 cm tree measured as 10.2 cm is neither an omission nor a
commission: a detection matched to a non-target reference is simply left out of the scores.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError, StemmapError
from .inventory import TREE_COLUMNS, Tree, parse_slice_column, read_trees_csv
from .io.text import read_table

# Accepted column names (lower case) → canonical field; the first name found wins.
_ALIASES = {
    "id": ("tree_id", "tree", "id", "treeid", "tree_no", "tree_nr", "nr"),
    "x": ("x_m", "x"),
    "y": ("y_m", "y"),
    "dbh_cm": ("dbh_cm", "dbh", "d_cm", "dbh_mm", "dbh_m"),
    "height_m": ("height_m", "height", "h_m", "h"),
    "crown_base_m": ("crown_base_m", "crown_base", "cbh_m"),
    "volume_m3": ("volume_m3", "volume"),
    "top_visible": ("top_visible",),
}
_DBH_SCALE = {"dbh_mm": 0.1, "dbh_m": 100.0}  # to centimetres


@dataclass
class TreeSet:
    """Trees as arrays (one row per tree); missing values are NaN. Used for both sides."""
    ids: list[str]
    xy: np.ndarray                       # (N, 2) m
    dbh_cm: np.ndarray
    height_m: np.ndarray
    crown_base_m: np.ndarray
    volume_m3: np.ndarray
    top_visible: np.ndarray | None = None  # bool, None when the source has no such column
    n_points: np.ndarray | None = None
    fit_rmse_cm: np.ndarray | None = None
    source: str = ""
    # the reference method's DBH (cm) and credibility per slice (from_m, to_m), and of the
    # chosen slice under the key None; empty when the trees have none
    slices: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, idx: np.ndarray) -> "TreeSet":
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return TreeSet([self.ids[i] for i in np.asarray(idx, int)], self.xy[idx], self.dbh_cm[idx],
                       self.height_m[idx], self.crown_base_m[idx], self.volume_m3[idx],
                       pick(self.top_visible), pick(self.n_points), pick(self.fit_rmse_cm), self.source,
                       {k: (d[idx], c[idx]) for k, (d, c) in self.slices.items()})


# ---------------------------------------------------------------------------------------- read
def _read_csv(path: Path) -> tuple[list[str], list[tuple[int, list[str]]], str]:
    """Header (lower case, stripped), (line number, row) pairs and delimiter of a CSV."""
    header, rows, delim = read_table(path)
    if not rows:
        raise InputError(path, "no trees (the file has a header but no rows)")
    return header, rows, delim


def _number(text: str, path: Path, line: int, col: str, delim: str, required: bool) -> float:
    s = text.strip()
    if s == "" or s.lower() in ("na", "nan", "null", "none"):
        if required:
            raise InputError(path, f"line {line}, column {col}: value is empty")
        return math.nan
    if delim != ",":
        s = s.replace(",", ".")  # decimal comma in ;-separated tables
    try:
        v = float(s)
    except ValueError:
        raise InputError(path, f"line {line}, column {col}: {text.strip()!r} is not a number") from None
    if required and not math.isfinite(v):
        raise InputError(path, f"line {line}, column {col}: {text.strip()!r} is not a finite number")
    return v


def _find(header: list[str], key: str) -> str | None:
    return next((a for a in _ALIASES[key] if a in header), None)


def _select_plot(path: Path, header: list[str], rows: list[tuple[int, list[str]]], plot):
    """Rows of one plot of a multi-plot tally (``plot`` column)."""
    if "plot" not in header:
        if plot is not None:
            raise InputError(path, f"no 'plot' column to select plot {plot} from")
        return rows
    k = header.index("plot")
    values = [r[k].strip() if k < len(r) else "" for _, r in rows]
    plots = sorted(set(values), key=lambda s: (len(s), s))
    if plot is None:
        if len(plots) > 1:
            shown = ", ".join(plots[:12]) + (", ..." if len(plots) > 12 else "")
            raise InputError(path, f"holds {len(plots)} plots ({shown}): choose one with --plot")
        return rows

    def same(v: str) -> bool:
        if v == str(plot).strip():
            return True
        try:
            return float(v) == float(plot)
        except ValueError:
            return False

    chosen = [r for r, v in zip(rows, values) if same(v)]
    if not chosen:
        raise InputError(path, f"no plot {plot} (plots: {', '.join(plots[:12])})")
    return chosen


def read_reference(path: str | Path, plot: str | int | None = None) -> TreeSet:
    """Step 1: read a reference tally (field tally, truth_trees.csv or any id/x/y/DBH table).

    Column names are case-insensitive; ``x_m``/``x``, ``y_m``/``y``, ``dbh_cm`` (or ``dbh``,
    ``dbh_mm``, ``dbh_m``), an id (``tree_id``, ``tree``, ``id``) are required; heights, crown
    base, volume and ``top_visible`` are read when present. ``plot`` picks one plot of a
    multi-plot tally (a ``plot`` column); a multi-plot file without ``plot`` is an error.
    """
    path = Path(path)
    header, rows, delim = _read_csv(path)
    cols = {k: _find(header, k) for k in _ALIASES}
    shown = {"id": "tree_id (or tree, id)", "x": "x_m (or x)", "y": "y_m (or y)", "dbh_cm": "dbh_cm"}
    missing = [shown[k] for k in shown if cols[k] is None]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)} (found: {', '.join(header)})")
    rows = _select_plot(path, header, rows, plot)
    idx = {k: header.index(c) for k, c in cols.items() if c is not None}
    n = len(rows)
    vals = {k: np.full(n, np.nan) for k in idx if k != "id"}
    ids = []
    for r_i, (line, row) in enumerate(rows):
        row = row + [""] * (len(header) - len(row))
        ident = row[idx["id"]].strip()
        if not ident:
            raise InputError(path, f"line {line}, column {cols['id']}: value is empty")
        ids.append(ident[:-2] if ident.endswith(".0") and ident[:-2].isdigit() else ident)
        for k in vals:
            vals[k][r_i] = _number(row[idx[k]], path, line, cols[k], delim, k in ("x", "y", "dbh_cm"))
    dbh = vals["dbh_cm"] * _DBH_SCALE.get(cols["dbh_cm"], 1.0)
    nan = np.full(n, np.nan)
    top = vals.get("top_visible")
    return TreeSet(
        ids=ids, xy=np.column_stack([vals["x"], vals["y"]]), dbh_cm=dbh,
        height_m=vals.get("height_m", nan), crown_base_m=vals.get("crown_base_m", nan),
        volume_m3=vals.get("volume_m3", nan),
        top_visible=None if top is None else np.nan_to_num(top, nan=0.0) > 0.5,
        source=str(path) + (f" (plot {plot})" if plot is not None else ""))


def trees_from_rows(rows: list[dict]) -> list[Tree]:
    """Tree records from trees.csv rows (``read_trees_csv`` dicts of floats or None)."""
    out = []
    for r in rows:
        kw = {c: r.get(c) for c in TREE_COLUMNS if c in r}
        kw["tree_id"] = int(kw["tree_id"])
        kw["n_points"] = int(kw.get("n_points") or 0)
        kw["quality"] = float(kw.get("quality") or 0.0)
        if kw.get("top_visible") is not None:
            kw["top_visible"] = bool(kw["top_visible"])
        kw.setdefault("z_ground", 0.0)
        if kw["z_ground"] is None:
            kw["z_ground"] = float("nan")
        t = Tree(**kw)
        for name, v in r.items():
            key = parse_slice_column(name)
            if key is not None:
                dbh, cred = t.slices.get(key[1:], (None, None))
                t.slices[key[1:]] = (v, cred) if key[0] == "dbh" else (dbh, v)
        out.append(t)
    return out


def read_trees(path: str | Path) -> list[Tree]:
    """Our trees.csv (``stemmap.inventory`` columns) as Tree records; one-line errors."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found")
    try:
        rows = read_trees_csv(path)
    except ValueError as exc:
        raise InputError(path, f"not a trees.csv table ({exc})") from None
    with open(path, encoding="utf-8") as f:
        header = [h.strip() for h in (f.readline().split(","))]
    if header == [""]:
        raise InputError(path, "empty file")
    missing = [c for c in ("tree_id", "x", "y", "dbh_cm") if c not in header]
    if missing:
        raise InputError(path, f"missing column(s): {', '.join(missing)}")
    bad = next((i for i, r in enumerate(rows) if any(r.get(c) is None for c in ("tree_id", "x", "y", "dbh_cm"))), None)
    if bad is not None:
        raise InputError(path, f"line {bad + 2}: tree_id, x, y and dbh_cm must not be empty")
    return trees_from_rows(rows)


def tree_set(trees, offset=None) -> TreeSet:
    """A TreeSet from Tree records, trees.csv row dicts, a trees.csv path or a TreeSet;
    ``offset`` (a cloud's origin, as in ``trees_to_csv``) is added to x, y."""
    if isinstance(trees, TreeSet):
        return trees
    source = ""
    if isinstance(trees, (str, Path)):
        source, trees = str(trees), read_trees(trees)
    trees = [t if isinstance(t, Tree) else trees_from_rows([t])[0] for t in trees]
    f = lambda name: np.array([np.nan if getattr(t, name) is None else getattr(t, name) for t in trees], float)  # noqa: E731
    has_top = any(t.top_visible is not None for t in trees)
    slices = {}
    for key in dict.fromkeys(k for t in trees for k in getattr(t, "slices", {})):
        v = [getattr(t, "slices", {}).get(key, (None, None)) for t in trees]
        slices[key] = tuple(np.array([np.nan if a[j] is None else a[j] for a in v], float) for j in (0, 1))
    if any(t.slice_dbh_cm is not None for t in trees):
        slices[None] = (f("slice_dbh_cm"), f("credibility"))
    return TreeSet(
        ids=[str(t.tree_id) for t in trees],
        xy=np.array([[t.x, t.y] for t in trees], float).reshape(-1, 2)
        + (0.0 if offset is None else np.asarray(offset, float)[:2]),
        dbh_cm=f("dbh_cm"), height_m=f("height_m"), crown_base_m=f("crown_base_m"),
        volume_m3=f("volume_m3"),
        top_visible=np.array([bool(t.top_visible) for t in trees]) if has_top else None,
        n_points=np.array([t.n_points for t in trees], float), fit_rmse_cm=f("fit_rmse_cm"),
        source=source, slices=slices)


def read_station_xy(stations) -> np.ndarray:
    """Station positions (K, 2) from stations.csv / truth_stations.csv, dicts or an array."""
    if stations is None:
        return np.zeros((0, 2))
    if isinstance(stations, (str, Path)):
        path = Path(stations)
        header, rows, delim = _read_csv(path)
        if "x" not in header or "y" not in header:
            raise InputError(path, "missing column(s): " + ", ".join(c for c in ("x", "y") if c not in header))
        ix, iy = header.index("x"), header.index("y")
        return np.array([[_number(r[ix], path, k, "x", delim, True), _number(r[iy], path, k, "y", delim, True)]
                         for k, r in rows], float)
    if len(stations) and isinstance(stations[0], dict):
        return np.array([[float(s["x"]), float(s["y"])] for s in stations], float)
    return np.asarray(stations, float).reshape(len(stations), -1)[:, :2]


def read_station_poses(path) -> list[np.ndarray]:
    """The 4x4 station matrices (m00..m33) of a stations.csv / truth_stations.csv."""
    path = Path(path)
    header, rows, delim = _read_csv(path)
    names = [f"m{i}{j}" for i in range(4) for j in range(4)]
    missing = [c for c in names if c not in header]
    if missing:
        raise InputError(path, "missing column(s): " + ", ".join(missing))
    idx = [header.index(c) for c in names]
    return [np.array([_number(r[i], path, k, c, delim, True) for i, c in zip(idx, names)]).reshape(4, 4)
            for k, r in rows]


def pose_errors(poses: list[np.ndarray], truth: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Registration error of every station: translation (m) and heading (degrees) of
    truth⁻¹ · estimate."""
    dt, dyaw = [], []
    for E, T in zip(poses, truth):
        D = np.linalg.inv(T) @ E
        dt.append(float(np.linalg.norm(D[:3, 3])))
        dyaw.append(abs(float(np.degrees(np.arctan2(D[1, 0], D[0, 0])))))
    return np.array(dt), np.array(dyaw)


# ------------------------------------------------------------------------------- align, match
def match_trees(det_xy: np.ndarray, ref_xy: np.ndarray, det_dbh: np.ndarray | None = None,
                ref_dbh: np.ndarray | None = None, gate_m: float = 0.5,
                dbh_weight_m_per_cm: float = 0.01, admissible=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3: one-to-one optimal matching of detections to reference trees within ``gate_m``.

    Candidate pairs are those closer than the gate (and, with ``admissible(i, j) -> mask``,
    allowed by it); each connected group of candidates is solved by the Hungarian method on
    cost = distance + ``dbh_weight_m_per_cm`` · |ΔDBH| with non-pairs priced above any full
    assignment, so the matching has the most pairs possible and, among those, the least total
    cost. Returns (detection index, reference index, distance m).
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    nd, nr = len(det_xy), len(ref_xy)
    if nd == 0 or nr == 0:
        return empty
    cand = cKDTree(det_xy).sparse_distance_matrix(cKDTree(ref_xy), gate_m, output_type="ndarray")
    if len(cand) == 0:
        return empty
    i, j, d = cand["i"].astype(int), cand["j"].astype(int), cand["v"].astype(float)
    if admissible is not None:
        ok = np.asarray(admissible(i, j), bool)
        i, j, d = i[ok], j[ok], d[ok]
        if len(i) == 0:
            return empty
    cost = d.copy()
    if det_dbh is not None and ref_dbh is not None and dbh_weight_m_per_cm > 0:
        cost += dbh_weight_m_per_cm * np.nan_to_num(np.abs(det_dbh[i] - ref_dbh[j]), nan=0.0)
    graph = coo_matrix((np.ones(len(i)), (i, nd + j)), shape=(nd + nr, nd + nr))
    _, label = connected_components(graph, directed=False)
    comp = label[i]
    out_i, out_j, out_d = [], [], []
    for c in np.unique(comp):  # loop over groups of nearby trees, not over points
        e = np.flatnonzero(comp == c)
        di, dinv = np.unique(i[e], return_inverse=True)
        rj, rinv = np.unique(j[e], return_inverse=True)
        big = 1.0 + cost[e].sum()
        C = np.full((len(di), len(rj)), big)
        C[dinv, rinv] = cost[e]
        D = np.full_like(C, np.inf)
        D[dinv, rinv] = d[e]
        a, b = linear_sum_assignment(C)
        ok = C[a, b] < big
        out_i.append(di[a[ok]])
        out_j.append(rj[b[ok]])
        out_d.append(D[a[ok], b[ok]])
    oi, oj, od = np.concatenate(out_i), np.concatenate(out_j), np.concatenate(out_d)
    order = np.argsort(oj, kind="stable")
    return oi[order], oj[order], od[order]


@dataclass
class Alignment:
    """A 2D rigid transform (3x3) mapping stem-map coordinates into the reference frame."""
    T: np.ndarray
    n_pairs: int
    rmse_m: float
    iterations: int

    def to_dict(self) -> dict:
        return {"yaw_deg": float(np.degrees(np.arctan2(self.T[1, 0], self.T[0, 0]))),
                "tx_m": float(self.T[0, 2]), "ty_m": float(self.T[1, 2]),
                "n_pairs": self.n_pairs, "rmse_m": _num(self.rmse_m), "iterations": self.iterations}


def coarse_align(det: TreeSet, ref: TreeSet, gate_m: float = 0.5, max_rotation_deg: float = 180.0,
                 step_deg: float | None = None) -> np.ndarray:
    """Step 2a (optional): a global start for step 2 when the frames differ by a rotation.

    For each trial rotation within ±``max_rotation_deg`` every detection–reference offset votes
    in a grid of ``gate_m`` cells; the mean offset of the fullest cell is the translation, and the
    trial that brings the most detections within ``gate_m`` of a reference tree wins. The step
    (default) keeps the arc error at the stem map's edge below half the gate.
    """
    from scipy.spatial import cKDTree

    from .geometry.rigid import se2

    extent = float(np.max(np.linalg.norm(det.xy - det.xy.mean(0), axis=1), initial=1.0))
    step = step_deg or float(np.clip(np.degrees(0.5 * gate_m / max(extent, 1e-6)), 0.1, 2.0))
    ref_tree = cKDTree(ref.xy)
    best = (-1, np.inf, np.eye(3))
    for th in np.radians(np.arange(-max_rotation_deg, max_rotation_deg + step / 2, step)):
        T = se2(th, 0.0, 0.0)
        p = det.xy @ T[:2, :2].T
        off = (ref.xy[None, :, :] - p[:, None, :]).reshape(-1, 2)
        _, inv, cnt = np.unique(np.floor(off / gate_m).astype(np.int64), axis=0,
                                return_inverse=True, return_counts=True)
        t = off[inv.ravel() == np.argmax(cnt)].mean(0)
        d, _ = ref_tree.query(p + t)
        ok = d <= gate_m
        score, resid = int(ok.sum()), float(np.mean(d[ok] ** 2)) if ok.any() else np.inf
        if (score, -resid) > (best[0], -best[1]):
            best = (score, resid, se2(th, *t))
    return best[2]


def align_rigid(det: TreeSet, ref: TreeSet, gate_m: float = 0.5, search_m: float = 2.0,
                iterations: int = 40, dbh_weight_m_per_cm: float = 0.01,
                start: np.ndarray | None = None) -> Alignment:
    """Step 2: 2D rigid alignment of the stem map onto the reference (ICP on stem centres).

    From ``start`` (default the identity), alternate optimal matching (gate shrinking
    geometrically from ``search_m`` to ``gate_m``) and a Kabsch fit of the matched centres,
    until the matching at the final gate no longer changes. Needs ≥ 3 pairs; raises
    StemmapError otherwise.
    """
    from .geometry.rigid import apply, kabsch

    T = np.eye(3) if start is None else np.asarray(start, float)
    last = None
    k = 0
    for k in range(1, iterations + 1):
        g = max(gate_m, search_m * 0.7 ** (k - 1))
        i, j, _ = match_trees(apply(T, det.xy), ref.xy, det.dbh_cm, ref.dbh_cm, g, dbh_weight_m_per_cm)
        if len(i) < 3:
            if g > gate_m:
                continue
            break
        T = kabsch(det.xy[i], ref.xy[j])
        key = (g, tuple(i), tuple(j))
        if g == gate_m and key == last:
            break
        last = key
    i, j, d = match_trees(apply(T, det.xy), ref.xy, det.dbh_cm, ref.dbh_cm, gate_m, dbh_weight_m_per_cm)
    if len(i) < 3:
        raise StemmapError(f"alignment failed: only {len(i)} stem(s) pair with the reference "
                           f"within {search_m} m (need 3); check frames or use a larger search")
    return Alignment(T, len(i), float(np.sqrt(np.mean(d ** 2))), k)


# -------------------------------------------------------------------------------------- score
def _num(v):
    """JSON-safe float: NaN/inf → None."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass
class ErrorStats:
    """Errors of measured against reference values: n, bias, MAE, RMSE, SD, relative (%)."""
    n: int
    bias: float
    mae: float
    rmse: float
    sd: float
    rel_bias_pct: float
    rel_rmse_pct: float

    def to_dict(self, prefix: str, unit: str) -> dict:
        return {f"{prefix}_n": self.n, f"{prefix}_bias_{unit}": _num(self.bias),
                f"{prefix}_mae_{unit}": _num(self.mae), f"{prefix}_rmse_{unit}": _num(self.rmse),
                f"{prefix}_sd_{unit}": _num(self.sd), f"{prefix}_rel_bias_pct": _num(self.rel_bias_pct),
                f"{prefix}_rel_rmse_pct": _num(self.rel_rmse_pct)}


def error_stats(measured: np.ndarray, reference: np.ndarray) -> ErrorStats:
    """Errors over the pairs where both values are known (also the hook for per-slice stats)."""
    m, r = np.asarray(measured, float), np.asarray(reference, float)
    ok = np.isfinite(m) & np.isfinite(r)
    e = m[ok] - r[ok]
    if not len(e):
        return ErrorStats(0, *(math.nan,) * 6)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(r[ok] != 0, 100.0 * e / r[ok], np.nan)
    rel = rel[np.isfinite(rel)]
    return ErrorStats(
        n=int(len(e)), bias=float(e.mean()), mae=float(np.abs(e).mean()),
        rmse=float(np.sqrt(np.mean(e ** 2))), sd=float(e.std(ddof=1)) if len(e) > 1 else math.nan,
        rel_bias_pct=float(rel.mean()) if len(rel) else math.nan,
        rel_rmse_pct=float(np.sqrt(np.mean(rel ** 2))) if len(rel) else math.nan)


EVALUATION_COLUMNS = [
    "status", "ref_id", "tree_id", "dbh_ref_cm", "dbh_cm", "error_cm", "error_pct", "fit_rmse_cm",
    "n_points", "distance_m", "height_ref_m", "height_m", "crown_base_ref_m", "crown_base_m",
    "x_ref", "y_ref", "x", "y", "slice_dbh_cm", "slice_error_cm", "credibility"]


@dataclass
class SliceStats:
    """Step 5: errors of the reference method's DBH of one slice interval (``lo``–``hi`` m; both
    None for the chosen slice) over the matched trees with that DBH. Variances are sample
    variances (n − 1); the relative error is |error| / reference DBH in %; ``r_credibility``:
    Pearson's correlation between the credibility and the absolute error (None below 3 trees
    or without spread)."""
    lo: float | None
    hi: float | None
    n: int
    bias: float
    abs_mean: float
    abs_var: float
    rel_mean_pct: float
    rel_var_pct2: float
    rmse: float
    r_credibility: float

    def to_dict(self) -> dict:
        m = lambda v: f"{v:.2f}".rstrip("0") + ("0" if f"{v:.2f}".rstrip("0").endswith(".") else "")  # noqa: E731
        label = "chosen" if self.lo is None else f"{m(self.lo)}-{m(self.hi)}"  # e.g. "1.0-1.1"
        return {"slice": label, "from_m": self.lo, "to_m": self.hi, "n": self.n, "bias_cm": _num(self.bias),
                "abs_error_mean_cm": _num(self.abs_mean), "abs_error_var_cm2": _num(self.abs_var),
                "rel_error_mean_pct": _num(self.rel_mean_pct), "rel_error_var_pct2": _num(self.rel_var_pct2),
                "rmse_cm": _num(self.rmse), "credibility_abs_error_r": _num(self.r_credibility)}


def slice_stats(measured: np.ndarray, reference: np.ndarray, credibility: np.ndarray,
                lo: float | None = None, hi: float | None = None) -> SliceStats:
    """Step 5 for one slice (see ``SliceStats``), over the pairs where both DBHs are known."""
    m, r, c = (np.asarray(a, float) for a in (measured, reference, credibility))
    ok = np.isfinite(m) & np.isfinite(r) & (r > 0)
    e = m[ok] - r[ok]
    n = int(len(e))
    if not n:
        return SliceStats(lo, hi, 0, *(math.nan,) * 7)
    a = np.abs(e)
    rel = 100.0 * a / r[ok]
    var = (lambda x: float(np.var(x, ddof=1)) if n > 1 else math.nan)  # noqa: E731
    cc, aa = c[ok], a
    has = np.isfinite(cc)
    corr = math.nan
    if has.sum() >= 3 and np.ptp(cc[has]) > 0 and np.ptp(aa[has]) > 0:
        corr = float(np.corrcoef(cc[has], aa[has])[0, 1])
    return SliceStats(lo, hi, n, float(e.mean()), float(a.mean()), var(a), float(rel.mean()), var(rel),
                      float(np.sqrt(np.mean(e ** 2))), corr)


@dataclass
class Evaluation:
    """The result of ``evaluate``: counts, rates, error statistics and the per-tree table.

    ``rows`` has one dict per matched pair (status "matched"), omitted reference tree
    ("omission"), unmatched counted detection ("commission") and detection matched to a
    non-target reference ("excluded"); columns ``EVALUATION_COLUMNS``, x/y in the reference
    frame (detections after alignment).
    """
    n_reference: int
    n_detected: int
    n_matched: int
    detection_rate: float
    commission_rate: float
    omission_rate: float
    dbh: ErrorStats
    position_rmse_m: float
    position_bias_m: tuple[float, float]
    height: ErrorStats
    height_top_visible: ErrorStats | None
    crown_base: ErrorStats
    volume: ErrorStats
    rows: list[dict]
    settings: dict
    alignment: Alignment | None = None
    reference_source: str = ""
    trees_source: str = ""
    warnings: list[str] = field(default_factory=list)
    slices: list[SliceStats] = field(default_factory=list)  # step 5: per slice, then the chosen one

    def summary(self) -> dict:
        """The evaluation.json dict (for summary.json)."""
        return self.to_dict()

    @property
    def matched(self) -> list[dict]:
        return [r for r in self.rows if r["status"] == "matched"]

    def to_dict(self) -> dict:
        """The evaluation.json content (NaN written as null)."""
        d = {"reference": self.reference_source, "trees": self.trees_source,
             "n_reference": self.n_reference, "n_detected": self.n_detected,
             "n_matched": self.n_matched, "n_omitted": self.n_reference - self.n_matched,
             "n_commission": sum(r["status"] == "commission" for r in self.rows),
             "detection_rate": _num(self.detection_rate), "commission_rate": _num(self.commission_rate),
             "omission_rate": _num(self.omission_rate)}
        d |= self.dbh.to_dict("dbh", "cm")
        d |= {"position_rmse_m": _num(self.position_rmse_m),
              "position_bias_x_m": _num(self.position_bias_m[0]),
              "position_bias_y_m": _num(self.position_bias_m[1])}
        d |= self.height.to_dict("height", "m")
        if self.height_top_visible is not None:
            d |= self.height_top_visible.to_dict("height_top_visible", "m")
        d |= self.crown_base.to_dict("crown_base", "m")
        d |= self.volume.to_dict("volume", "m3")
        d["reference_slices"] = [q.to_dict() for q in self.slices]
        d["alignment"] = None if self.alignment is None else self.alignment.to_dict()
        d["omitted_ref_ids"] = [r["ref_id"] for r in self.rows if r["status"] == "omission"]
        d["commission_tree_ids"] = [r["tree_id"] for r in self.rows if r["status"] == "commission"]
        d["settings"] = self.settings
        d["warnings"] = self.warnings
        return d


def _in_region(xy: np.ndarray, stations_xy: np.ndarray, max_distance_m: float | None) -> np.ndarray:
    if max_distance_m is None:
        return np.ones(len(xy), bool)
    if not len(xy):
        return np.zeros(0, bool)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(stations_xy).query(xy)
    return d <= max_distance_m


def evaluate(trees, reference, *, plot: str | int | None = None, min_dbh_cm: float = 7.0,
             stations=None, max_distance_m: float | None = None, gate_m: float = 0.5,
             dbh_weight_m_per_cm: float = 0.01, align: bool = False,
             align_search_m: float = 2.0, align_rotation_deg: float = 0.0,
             offset=None) -> Evaluation:
    """Compare a stem map with a reference tally (steps 1-4 of the module docstring).

    ``trees``: Tree records, trees.csv rows or a trees.csv path. ``reference``: a path (with
    ``plot`` for a multi-plot tally) or a TreeSet. ``stations``: positions in the stem map's
    frame (stations.csv / truth_stations.csv path, dicts or an array); with ``max_distance_m``
    only trees within that distance of a station are scored (no stations: the reference origin,
    i.e. the plot centre of a field tally). ``gate_m``: largest centre distance of a pair, m.
    ``align``: rigid 2D alignment onto the reference (step 2) from the identity, or, with
    ``align_rotation_deg`` > 0, from a global search over rotations within ± that angle and any
    translation (step 2a; 180 = unknown heading).
    ``offset``: the cloud origin to add to Tree x, y (trees held relative to ``Cloud.offset``);
    not needed for a trees.csv, which already holds it.
    """
    from .geometry.rigid import apply

    if gate_m <= 0:
        raise StemmapError(f"gate_m must be > 0 (got {gate_m})")
    if max_distance_m is not None and max_distance_m <= 0:
        raise StemmapError(f"max_distance_m must be > 0 (got {max_distance_m})")
    det = tree_set(trees, offset)
    ref = reference if isinstance(reference, TreeSet) else read_reference(reference, plot)
    if not len(ref):
        raise InputError(ref.source or "reference", "no trees")
    warnings = []
    alignment = None
    T = np.eye(3)
    if align and len(det):
        start = coarse_align(det, ref, gate_m, align_rotation_deg) if align_rotation_deg > 0 else None
        alignment = align_rigid(det, ref, gate_m, align_search_m, dbh_weight_m_per_cm=dbh_weight_m_per_cm,
                                start=start)
        T = alignment.T
        possible = min(len(det), len(ref))
        if alignment.n_pairs < 0.5 * possible:
            warnings.append(f"alignment paired only {alignment.n_pairs} of {possible} possible stems: the "
                            "frames may differ by more than the search; try a global rotation search")
    det_xy = apply(T, det.xy) if len(det) else det.xy
    st_xy = read_station_xy(stations)
    if len(st_xy):
        st_xy = apply(T, st_xy)
    elif max_distance_m is not None:
        st_xy = np.zeros((1, 2))

    target = (ref.dbh_cm >= min_dbh_cm) & _in_region(ref.xy, st_xy, max_distance_m)
    counted = (det.dbh_cm >= min_dbh_cm) & _in_region(det_xy, st_xy, max_distance_m)
    i, j, dist = match_trees(det_xy, ref.xy, det.dbh_cm, ref.dbh_cm, gate_m, dbh_weight_m_per_cm)
    det_ref = np.full(len(det), -1)
    det_ref[i] = j
    ref_det = np.full(len(ref), -1)
    ref_det[j] = i
    det_dist = np.full(len(det), np.nan)
    det_dist[i] = dist

    keep = target[j]
    mi, mj, md = i[keep], j[keep], dist[keep]
    n_ref, n_det, n_match = int(target.sum()), int(counted.sum()), int(len(mi))
    commission = np.flatnonzero(counted & (det_ref < 0))
    omitted = np.flatnonzero(target & (ref_det < 0))
    excluded = np.flatnonzero((det_ref >= 0) & ~target[np.maximum(det_ref, 0)])
    if n_ref == 0:
        warnings.append(f"no reference tree has DBH ≥ {min_dbh_cm} cm inside the evaluated region")

    def val(a, k):
        return None if a is None or k < 0 else _num(a[k])

    def row(status, r, t, d=math.nan):
        dr, dm = val(ref.dbh_cm, r), val(det.dbh_cm, t)
        err = None if dr is None or dm is None else dm - dr
        return {"status": status, "ref_id": ref.ids[r] if r >= 0 else None,
                "tree_id": det.ids[t] if t >= 0 else None, "dbh_ref_cm": dr, "dbh_cm": dm,
                "error_cm": err, "error_pct": None if err is None or not dr else 100.0 * err / dr,
                "fit_rmse_cm": val(det.fit_rmse_cm, t),
                "n_points": None if det.n_points is None or t < 0 else int(det.n_points[t]),
                "distance_m": _num(d), "height_ref_m": val(ref.height_m, r), "height_m": val(det.height_m, t),
                "crown_base_ref_m": val(ref.crown_base_m, r), "crown_base_m": val(det.crown_base_m, t),
                "x_ref": val(ref.xy[:, 0], r), "y_ref": val(ref.xy[:, 1], r),
                "x": val(det_xy[:, 0], t), "y": val(det_xy[:, 1], t),
                "slice_dbh_cm": val(chosen[0], t), "credibility": val(chosen[1], t),
                "slice_error_cm": None if dr is None or val(chosen[0], t) is None else val(chosen[0], t) - dr}

    chosen = det.slices.get(None, (None, None))

    rows = [row("matched", r, t, d) for t, r, d in zip(mi, mj, md)]
    rows += [row("omission", r, -1) for r in omitted]
    rows += [row("commission", -1, t) for t in commission]
    rows += [row("excluded", det_ref[t], t, det_dist[t]) for t in excluded]

    dxy = det_xy[mi] - ref.xy[mj]
    top = None
    if ref.top_visible is not None:
        tv = ref.top_visible[mj]
        top = error_stats(det.height_m[mi][tv], ref.height_m[mj][tv])
    settings = {"min_dbh_cm": min_dbh_cm, "max_distance_m": max_distance_m, "gate_m": gate_m,
                "dbh_weight_m_per_cm": dbh_weight_m_per_cm, "align": align,
                "align_search_m": align_search_m, "align_rotation_deg": align_rotation_deg, "plot": plot,
                "n_stations": int(len(read_station_xy(stations)))}
    return Evaluation(
        n_reference=n_ref, n_detected=n_det, n_matched=n_match,
        detection_rate=n_match / n_ref if n_ref else math.nan,
        commission_rate=len(commission) / n_det if n_det else math.nan,
        omission_rate=len(omitted) / n_ref if n_ref else math.nan,
        dbh=error_stats(det.dbh_cm[mi], ref.dbh_cm[mj]),
        position_rmse_m=float(np.sqrt(np.mean(np.sum(dxy ** 2, 1)))) if n_match else math.nan,
        position_bias_m=tuple(dxy.mean(0)) if n_match else (math.nan, math.nan),
        height=error_stats(det.height_m[mi], ref.height_m[mj]), height_top_visible=top,
        crown_base=error_stats(det.crown_base_m[mi], ref.crown_base_m[mj]),
        volume=error_stats(det.volume_m3[mi], ref.volume_m3[mj]),
        rows=rows, settings=settings, alignment=alignment, reference_source=ref.source,
        trees_source=det.source, warnings=warnings,
        slices=[slice_stats(d[mi], ref.dbh_cm[mj], c[mi], *((None, None) if k is None else k))
                for k, (d, c) in sorted(det.slices.items(), key=lambda kv: (kv[0] is None, kv[0] or (0, 0)))])


# -------------------------------------------------------------------------------------- write
def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def evaluation_csv(ev: Evaluation) -> str:
    """The per-tree table (evaluation_trees.csv) as text."""
    import io
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EVALUATION_COLUMNS)
    for r in ev.rows:
        w.writerow([_fmt(r[c]) for c in EVALUATION_COLUMNS])
    return buf.getvalue()


def _save_figure(fig, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from .io.atomic import atomic_path
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)


def dbh_figures(ev: Evaluation):
    """Matplotlib figures (no pyplot state): measured vs reference DBH with the 1:1 line, and
    the histogram of DBH errors."""
    from matplotlib.figure import Figure

    m = ev.matched
    ref = np.array([r["dbh_ref_cm"] for r in m], float)
    mea = np.array([r["dbh_cm"] for r in m], float)
    f1 = Figure(figsize=(5, 5))
    ax = f1.add_subplot()
    lim = [0.0, float(max(ref.max(initial=0), mea.max(initial=0)) * 1.08 + 1)]
    ax.plot(lim, lim, color="0.4", lw=1, label="1:1")
    ax.scatter(ref, mea, s=16, color="tab:green", edgecolor="k", lw=0.4, label=f"{len(m)} matched trees")
    ax.set(xlim=lim, ylim=lim, xlabel="reference DBH (cm)", ylabel="measured DBH (cm)", aspect="equal",
           title=f"DBH: bias {ev.dbh.bias:+.2f} cm, RMSE {ev.dbh.rmse:.2f} cm" if ev.dbh.n else "DBH")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    f1.tight_layout()
    f2 = Figure(figsize=(6, 4))
    ax = f2.add_subplot()
    err = mea - ref
    if len(err):
        span = max(float(np.ptp(err)), 1e-9)
        w = next((c for c in (0.1, 0.25, 0.5, 1.0, 2.0, 5.0) if span / c <= max(6, 2 * np.sqrt(len(err)))), 10.0)
        bins = np.arange(np.floor(err.min() / w) * w, err.max() + w, w)
        ax.hist(err, bins=bins if len(bins) > 1 else 1, color="tab:green", edgecolor="k", lw=0.4)
    ax.axvline(0, color="0.4", lw=1)
    ax.set(xlabel="DBH error, measured − reference (cm)", ylabel="trees", title="DBH errors")
    ax.grid(alpha=0.3)
    f2.tight_layout()
    return f1, f2


def write_evaluation(out, ev: Evaluation) -> list[Path]:
    """Write evaluation.json, evaluation_trees.csv, dbh_scatter.png and dbh_errors.png into
    ``out`` (an OutputDir or a folder path), each atomically. Returns the paths written."""
    from .io.atomic import write_text

    path = out.path if hasattr(out, "path") and callable(out.path) else (lambda n: Path(out) / n)
    written = []
    p = path("evaluation.json")
    write_text(p, json.dumps(ev.to_dict(), indent=2, ensure_ascii=False) + "\n")
    written.append(p)
    p = path("evaluation_trees.csv")
    write_text(p, evaluation_csv(ev))
    written.append(p)
    for name, fig in zip(("dbh_scatter.png", "dbh_errors.png"), dbh_figures(ev)):
        p = path(name)
        _save_figure(fig, p)
        written.append(p)
    return written


def run_evaluate_command(trees, reference, out_dir, *, plot=None, gate_m: float = 0.5,
                         min_dbh_cm: float = 7.0, stations=None, max_distance_m: float | None = None,
                         align: bool = False, align_rotation_deg: float = 0.0, force: bool = False,
                         report: bool = True, quiet: bool = True) -> dict:
    """``stemmap evaluate``: evaluate and write evaluation.json, evaluation_trees.csv, the two
    figures and (``report``) a report.html with the stem map and the evaluation, into a new
    ``out_dir``. A summary.json beside a trees.csv lends its plot figures to the report.
    Returns {"summary": evaluation.json dict, "written": paths, "evaluation": Evaluation}.
    ``quiet=False`` shows the steps' progress."""
    from .io.atomic import OutputDir
    from .progress import Steps

    with Steps(quiet) as steps:
        with steps.step("Matching the trees with the reference"):
            ev = evaluate(trees, reference, plot=plot, gate_m=gate_m, min_dbh_cm=min_dbh_cm, stations=stations,
                          max_distance_m=max_distance_m, align=align, align_rotation_deg=align_rotation_deg)
        od = OutputDir(out_dir, force)
        with steps.step("Writing the evaluation and report.html"):
            written = _write_evaluation_outputs(od, ev, trees, stations, report)
    return {"summary": ev.to_dict(), "written": written, "evaluation": ev}


def _write_evaluation_outputs(od, ev, trees, stations, report: bool) -> list:
    """evaluation.json, evaluation_trees.csv, the figures and report.html into ``od``."""
    try:
        write_evaluation(od, ev)
        if report:
            from .report.html import write_report
            summary = {}
            near = Path(trees).parent / "summary.json" if isinstance(trees, (str, Path)) else None
            if near is not None and near.is_file():
                try:
                    summary = json.loads(near.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    summary = {}
            run = {"command": "stemmap evaluate", "trees": ev.trees_source, "reference": ev.reference_source,
                   "settings": ev.settings}
            write_report(od.path("report.html"), trees, summary, stations=stations, evaluation=ev,
                         run_info=run, title="Stem map evaluation")
        return od.commit()
    except BaseException:
        od.abort()
        raise
