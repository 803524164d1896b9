"""Remeasurement accuracy on simulated pairs of campaigns (issue 7).

For each seed and period: ``stemmap simulate tls-slope --grow YEARS`` (20 % mortality, 10 %
ingrowth, the second campaign's stations placed differently, in its own frame), an
inventory of each campaign (``stemmap inventory``), then ``stemmap remeasure`` on the two
inventories (the permanent plot: the tally plot's 20 m circle). Scored against the truth
(truth_growth.csv; each inventory's trees are tied to truth trees by evaluate's one-to-one
matching in the campaign's own frame, which is the truth's):

- survivors matched correctly (of those both inventories detected, and of all), wrong matches,
- dead and ingrowth classified correctly (of those the inventories detected),
- ΔDBH RMSE of the correctly matched survivors,
- PAI of volume (gross growth: survivors + ingrowth, per ha and year) and net change against
  the truth's on the same area,
- the tally case: the old campaign a field tally (positions ±0.3 m, DBH ±0.5 cm) in its own frame.

    python benchmarks/remeasure.py --seeds 1 2 3 --years 5 10 --work /tmp/remeasure
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STEMMAP = [str(Path(sys.executable).with_name("stemmap"))]
PLOT_RADIUS = 20.0


def run(cmd: list[str]) -> float:
    t = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    return time.perf_counter() - t


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def num(v) -> float:
    return float(v) if v not in ("", None) else math.nan


def truth_ids(inventory: Path, truth_trees: Path) -> dict[str, int]:
    """Detected tree id → truth tree id (one-to-one within 0.5 m, the campaign's own frame)."""
    from stemmap.evaluate import match_trees, read_reference, tree_set

    det, ref = tree_set(inventory / "trees.csv"), read_reference(truth_trees)
    i, j, _ = match_trees(det.xy, ref.xy, det.dbh_cm, ref.dbh_cm, 0.5)
    return {det.ids[a]: int(ref.ids[b]) for a, b in zip(i, j)}


def plot_centre(campaign: Path) -> tuple[float, float]:
    """The tally plot's centre (world origin) in the campaign's frame, from truth_trees.csv."""
    from stemmap.geometry.rigid import kabsch

    rows = read_csv(campaign / "truth_trees.csv")
    w = np.array([[num(r["x_world"]), num(r["y_world"])] for r in rows])
    o = np.array([[num(r["x"]), num(r["y"])] for r in rows])
    T = kabsch(w, o)
    return float(T[0, 2]), float(T[1, 2])


def score(sim: Path, inv1: Path, inv2: Path, rm: Path) -> dict:
    """Scores of one remeasurement against the truth."""
    from stemmap.remeasure.match import inside

    growth = {int(r["tree_id"]): r for r in read_csv(sim / "truth_growth.csv")}
    meta = json.loads((sim / "truth_growth.json").read_text())
    T21 = np.asarray(meta["T_2_to_1"], float)
    summ = json.loads((rm / "remeasure.json").read_text())
    region = [np.asarray(p, float) for p in summ["area"]["polygons_old_frame"]]
    area = summ["area"]["area_m2"]
    years = summ["years"]
    id1 = truth_ids(inv1, sim / "campaign_1" / "truth_trees.csv")
    id2 = truth_ids(inv2, sim / "campaign_2" / "truth_trees.csv")
    rows = read_csv(rm / "remeasure_trees.csv")

    def in_region(xy):
        return bool(np.all([inside(p, np.asarray([xy], float))[0] for p in region]))

    # truth trees in the area (old position for survivors and dead, new one mapped for ingrowth)
    t_in = {}
    for tid, g in growth.items():
        if g["status"] == "ingrowth":
            p = T21[:2, :2] @ [num(g["x_2"]), num(g["y_2"])] + T21[:2, 2]
        else:
            p = (num(g["x_1"]), num(g["y_1"]))
        t_in[tid] = in_region(p)
    det1, det2 = set(id1.values()), set(id2.values())
    surv = [t for t, g in growth.items() if g["status"] == "survivor" and t_in[t]]
    surv_both = [t for t in surv if t in det1 and t in det2]
    dead = [t for t, g in growth.items() if g["status"] == "dead" and t_in[t] and t in det1]
    ingr = [t for t, g in growth.items() if g["status"] == "ingrowth" and t_in[t] and t in det2]
    correct, wrong, ddbh_err = set(), 0, []
    status_old, status_new = {}, {}
    for r in rows:
        a = id1.get(r["old_id"]) if r["old_id"] else None
        b = id2.get(r["new_id"]) if r["new_id"] else None
        if a is not None:
            status_old[a] = r["status"]
        if b is not None:
            status_new[b] = r["status"]
        if r["status"] != "survivor":
            continue
        if a is not None and a == b:
            correct.add(a)
            g = growth[a]
            if r["in_area"] == "1":  # the plot's survivors (outside it trees are seen from afar)
                ddbh_err.append(num(r["dbh_change_cm"]) - (num(g["dbh_2_cm"]) - num(g["dbh_1_cm"])))
        elif a is not None or b is not None:
            wrong += 1
    ok_surv = [t for t in surv_both if t in correct]
    ok_dead = [t for t in dead if status_old.get(t) == "dead"]
    ok_ingr = [t for t in ingr if status_new.get(t) == "ingrowth"]
    # the truth's volume figures on the same area
    ha = area / 1e4
    v = lambda t, k: num(growth[t][f"volume_{k}_m3"])  # noqa: E731
    in_s = [t for t in surv]
    sg = sum(v(t, 2) - v(t, 1) for t in in_s)
    ig = sum(v(t, 2) for t, g in growth.items() if g["status"] == "ingrowth" and t_in[t])
    v1 = sum(v(t, 1) for t, g in growth.items() if g["status"] != "ingrowth" and t_in[t])
    v2 = sum(v(t, 2) for t, g in growth.items() if g["status"] != "dead" and t_in[t])
    pai_true = (sg + ig) / ha / years
    net_true = (v2 - v1) / ha / years
    st = summ["stand"]
    pai = st.get("pai_volume_m3_per_ha_per_year")
    net = (st.get("volume_m3_per_ha_per_year") or {}).get("net_change")
    err = np.asarray(ddbh_err)
    return {
        "years": round(years, 2), "area_m2": round(area, 1),
        "survivors_truth": len(surv), "survivors_detected_both": len(surv_both),
        "survivors_correct": len(ok_surv), "wrong_matches": wrong,
        "survivors_correct_pct_of_detected": 100 * len(ok_surv) / max(len(surv_both), 1),
        "survivors_correct_pct_of_all": 100 * len(ok_surv) / max(len(surv), 1),
        "dead_detected": len(dead), "dead_correct": len(ok_dead), "ingrowth_detected": len(ingr),
        "ingrowth_correct": len(ok_ingr),
        "dead_ingrowth_correct_pct": 100 * (len(ok_dead) + len(ok_ingr)) / max(len(dead) + len(ingr), 1),
        "ddbh_rmse_cm": float(np.sqrt(np.mean(err ** 2))) if len(err) else None,
        "ddbh_bias_cm": float(np.mean(err)) if len(err) else None,
        "pai_m3_ha_yr": pai, "pai_true_m3_ha_yr": pai_true,
        "pai_error_pct": 100 * (pai - pai_true) / pai_true if pai is not None else None,
        "net_m3_ha_yr": net, "net_true_m3_ha_yr": net_true,
        "transform_method": summ["transform"]["method"], "gate_m": summ["transform"]["gate_m"],
    }


def make_tally(campaign: Path, out: Path, rng: np.random.Generator, sigma_m: float) -> None:
    """A field tally of campaign 1's plot in its own frame: positions ±sigma (per axis), DBH
    by tape ±0.5 cm, rotated and shifted arbitrarily (a local plot-centre frame)."""
    rows = [r for r in read_csv(campaign / "truth_trees.csv") if float(r["dbh_cm"]) >= 7.0]
    xy = np.array([[num(r["x"]), num(r["y"])] for r in rows])
    th = rng.uniform(-np.pi, np.pi)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    xy = (xy - xy.mean(0)) @ R.T + rng.normal(0, sigma_m, xy.shape)
    with open(out, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["tree", "x_m", "y_m", "dbh_cm"])
        for r, p in zip(rows, xy):
            w.writerow([r["tree_id"], f"{p[0]:.2f}", f"{p[1]:.2f}", f"{float(r['dbh_cm']) + rng.normal(0, 0.5):.1f}"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--years", type=float, nargs="+", default=[5, 10])
    ap.add_argument("--step", type=float, default=0.25, help="scanner angular step, degrees")
    ap.add_argument("--tally-sigma", type=float, default=0.3, help="tally position error σ per axis, m")
    ap.add_argument("--work", type=Path, default=Path("/tmp/remeasure_bench"))
    ap.add_argument("--reuse", action="store_true", help="keep simulations already in --work (the inventories always run)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "remeasure_latest")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in a.seeds:
        for years in a.years:
            sim = a.work / f"sim_s{seed}_y{years:g}"
            inv = [a.work / f"inv_s{seed}_y{years:g}_{k}" for k in (1, 2)]
            rm = a.work / f"rm_s{seed}_y{years:g}"
            t_sim = 0.0 if a.reuse and (sim / "truth_growth.json").exists() else run(STEMMAP + ["simulate", "tls-slope", "-o", str(sim), "--seed", str(seed), "--grow", f"{years:g}",
                                   "--step", str(a.step), "--force", "-q"])
            t_inv = [run(STEMMAP + ["inventory", *map(str, sorted((sim / f"campaign_{k}").glob("station_*.laz"))),
                                    "-o", str(inv[k - 1]), "--force", "-q"]) for k in (1, 2)]
            cx, cy = plot_centre(sim / "campaign_1")
            t_rm = run(STEMMAP + ["remeasure", str(inv[0]), str(inv[1]), "-o", str(rm), "--force", "-q",
                                  "--plot-radius", str(PLOT_RADIUS), "--plot-centre", f"{cx},{cy}"])
            r = {"seed": seed, "case": "scan-scan", **score(sim, inv[0], inv[1], rm),
                 "seconds": {"simulate": round(t_sim, 1), "inventory": [round(t, 1) for t in t_inv],
                             "remeasure": round(t_rm, 2)}}
            results.append(r)
            print(json.dumps(r), flush=True)
            # the same without the plot circle: all the area both campaigns cover (more dead and
            # ingrowth trees, the far ones seen from few stations)
            rmc = a.work / f"rmc_s{seed}_y{years:g}"
            run(STEMMAP + ["remeasure", str(inv[0]), str(inv[1]), "-o", str(rmc), "--force", "-q"])
            rc = {"seed": seed, "case": "scan-scan covered area", **score(sim, inv[0], inv[1], rmc)}
            results.append(rc)
            print(json.dumps(rc), flush=True)
            # the tally case: old = a taped tally of campaign 1, new = the scan of campaign 2
            tally = a.work / f"tally_s{seed}.csv"
            make_tally(sim / "campaign_1", tally, np.random.default_rng(seed), a.tally_sigma)
            rmt = a.work / f"rmt_s{seed}_y{years:g}"
            run(STEMMAP + ["remeasure", str(tally), str(inv[1]), "-o", str(rmt), "--force", "-q",
                           "--old-date", "2020-06-15"])
            tr = score_tally(sim, tally, inv[1], rmt)
            tr |= {"seed": seed, "case": "tally-scan", "years": years}
            results.append(tr)
            print(json.dumps(tr), flush=True)
    write_results(a, results)


def score_tally(sim: Path, tally: Path, inv2: Path, rm: Path) -> dict:
    """Matching scores when the old campaign is the tally (its ids are the truth ids)."""
    growth = {int(r["tree_id"]): r for r in read_csv(sim / "truth_growth.csv")}
    id2 = truth_ids(inv2, sim / "campaign_2" / "truth_trees.csv")
    summ = json.loads((rm / "remeasure.json").read_text())
    correct = wrong = 0
    for r in read_csv(rm / "remeasure_trees.csv"):
        if r["status"] != "survivor":
            continue
        b = id2.get(r["new_id"])
        if b is not None and b == int(r["old_id"]) and growth[b]["status"] == "survivor":
            correct += 1
        else:
            wrong += 1
    tallied = {int(r["tree"]) for r in read_csv(tally)}
    surv_both = [t for t in tallied if growth[t]["status"] == "survivor" and t in set(id2.values())]
    return {"survivors_in_both": len(surv_both), "survivors_correct": correct, "wrong_matches": wrong,
            "survivors_correct_pct": 100 * correct / max(len(surv_both), 1),
            "gate_m": summ["transform"]["gate_m"], "rmse_m": summ["transform"]["rmse_m"],
            "dead": summ["counts"]["dead"], "ingrowth": summ["counts"]["ingrowth"]}


def write_results(a, results: list[dict]) -> None:
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(results, indent=1))
    scan = [r for r in results if r["case"] == "scan-scan"]
    lines = [f"# Remeasurement (issue 7)\n\n`python benchmarks/remeasure.py --seeds {' '.join(map(str, a.seeds))} "
             f"--years {' '.join(f'{y:g}' for y in a.years)} --step {a.step}`\n",
             "| seed | years | survivors correct (of detected in both) | of all | wrong | dead ok | ingrowth ok | "
             "ΔDBH RMSE cm (bias) | PAI m³/ha/yr (truth) | PAI error | net m³/ha/yr (truth) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in scan:
        lines.append(f"| {r['seed']} | {r['years']:g} | {r['survivors_correct']}/{r['survivors_detected_both']} "
                     f"({r['survivors_correct_pct_of_detected']:.1f} %) | {r['survivors_correct_pct_of_all']:.1f} % | "
                     f"{r['wrong_matches']} | {r['dead_correct']}/{r['dead_detected']} | "
                     f"{r['ingrowth_correct']}/{r['ingrowth_detected']} | {r['ddbh_rmse_cm']:.2f} ({r['ddbh_bias_cm']:+.2f}) | "
                     f"{r['pai_m3_ha_yr']:.2f} ({r['pai_true_m3_ha_yr']:.2f}) | {r['pai_error_pct']:+.1f} % | "
                     f"{r['net_m3_ha_yr']:.2f} ({r['net_true_m3_ha_yr']:.2f}) |")
    lines += ["", "The same pairs on all the area both campaigns cover (no plot circle):", "",
              "| seed | years | area m² | survivors correct | wrong | dead ok | ingrowth ok | ΔDBH RMSE cm | PAI error |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r["case"] == "scan-scan covered area":
            lines.append(f"| {r['seed']} | {r['years']:g} | {r['area_m2']:.0f} | {r['survivors_correct']}/{r['survivors_detected_both']} "
                         f"| {r['wrong_matches']} | {r['dead_correct']}/{r['dead_detected']} | {r['ingrowth_correct']}/{r['ingrowth_detected']} "
                         f"| {r['ddbh_rmse_cm']:.2f} | {r['pai_error_pct']:+.1f} % |")
    lines += ["", "Tally (old, positions σ = %.2f m per axis, DBH σ 0.5 cm, own frame) against the new scan:" % a.tally_sigma, "",
              "| seed | years | survivors correct | wrong | gate m | RMS distance m |", "|---|---|---|---|---|---|"]
    for r in results:
        if r["case"] == "tally-scan":
            lines.append(f"| {r['seed']} | {r['years']:g} | {r['survivors_correct']}/{r['survivors_in_both']} "
                         f"({r['survivors_correct_pct']:.1f} %) | {r['wrong_matches']} | {r['gate_m']:.2f} | {r['rmse_m']:.3f} |")
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
