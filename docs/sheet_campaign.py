"""The sheet witness over a campaign: where its registration is absolute, and what every install
trial gave, from the campaign's own report (`sgloc eval --family scenarios/sheet.toml`).

Usage: python3 docs/sheet_campaign.py CAMPAIGN.json [CAMPAIGN.json ...] (a campaign split over
several runs, `--first-scene`: each scene once, from the first file that has it)
Prints the tables of docs/results.md ("The sheet over drawn scenes"): the registration by what
the install frame shows (the field's outline or lane in view, a tube map with plugged tubes, the
sheet's surface, the lens), the install from the sheet alone, the wrong entries refused, the
camera placed by each witness, and every scene where a wrong entry was taken or the sheet was
absolute and wrong.
"""

import json
import re
import sys


def quantile(values, p):
    values = sorted(v for v in values if v is not None)
    if not values:
        return None
    rank = max(1, int(-(-p * len(values) // 1)))
    return values[min(rank, len(values)) - 1]


def fmt(v, digits=2):
    return "-" if v is None else f"{v:.{digits}f}"


def main(paths):
    scenes, seen = [], set()
    for path in paths:
        for s in json.load(open(path))["per_scene"]:
            if s["method"] == "default" and s["scene"] not in seen:
                seen.add(s["scene"])
                scenes.append(s)
    scenes.sort(key=lambda s: s["scene"])
    trials = [(s, s["install"]) for s in scenes if isinstance(s.get("install"), dict) and "error" not in s["install"]]
    print(f"{len(scenes)} scenes, {len(trials)} with an install trial; failed: "
          f"{sum(1 for s in scenes if s['error'])} ({'; '.join(sorted(set((s['error'] or '')[:60] for s in scenes if s['error'])))})")

    def plugged(s):
        m = re.search(r"(\d+) tubes plugged", s["drawn"])
        return int(m.group(1)) if m else 0

    def surface(s):
        return "sheet surface" in s["drawn"]

    def proud_mm(s):
        m = re.search(r"([\d.]+) mm proud", s["drawn"])
        return float(m.group(1)) if m else 0.0

    def hfov_bin(t):
        h = t["hfov_deg"]
        return "40-55" if h < 55 else "55-70" if h < 70 else "70-85" if h < 85 else "85-95"

    groups = [
        ("every scene", lambda s, t: True),
        ("outline or lane in view", lambda s, t: t["outline_in_view"]),
        ("neither in view", lambda s, t: not t["outline_in_view"]),
        ("a tube map with plugged tubes", lambda s, t: plugged(s) > 0),
        ("no plugged tube", lambda s, t: plugged(s) == 0),
        ("plugs and the outline or lane", lambda s, t: plugged(s) > 0 and t["outline_in_view"]),
        ("plugs standing 5-10 mm proud", lambda s, t: plugged(s) > 0 and proud_mm(s) >= 5.0),
        ("plugs flush or under 5 mm proud", lambda s, t: plugged(s) > 0 and proud_mm(s) < 5.0),
        ("the sheet's surface drawn", lambda s, t: surface(s)),
        ("a clean sheet", lambda s, t: not surface(s)),
    ] + [(f"lens {b} deg", (lambda b: lambda s, t: hfov_bin(t) == b)(b)) for b in ["40-55", "55-70", "70-85", "85-95"]]
    print("\n| install frame | scenes | absolute | relative | failed | from the sheet: right / wrong / relative only / no answer | wrong entries refused |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, keep in groups:
        g = [(s, t) for s, t in trials if keep(s, t)]
        if not g:
            continue
        state = lambda v: sum(1 for _, t in g if t["sheet_state"] == v)
        fs = lambda v: sum(1 for _, t in g if t["install_from_sheet"] == v)
        refused = sum(t["wrong_entries_refused"] for _, t in g)
        tried = sum(t["wrong_entries_tried"] for _, t in g)
        print(f"| {name} | {len(g)} | {state('absolute')} | {state('relative')} | {state('failed')} | "
              f"{fs('right')} / {fs('wrong')} / {fs('relative_only')} / {fs('no_answer')} | {refused} of {tried} |")

    absolute = [(s, t) for s, t in trials if t["sheet_state"] == "absolute"]
    print("\nwrong entries refused where the sheet was absolute: "
          f"{sum(t['wrong_entries_refused'] for _, t in absolute)} of {sum(t['wrong_entries_tried'] for _, t in absolute)}")
    kinds = {}
    for s, t in trials:
        for a in t["accepted"]:
            kind = re.sub(r"claw \d", "claw N", a["entry"])
            kinds.setdefault((t["sheet_state"], kind, a["answer"][:40]), 0)
            kinds[(t["sheet_state"], kind, a["answer"][:40])] += 1
    print("accepted wrong entries by the sheet's state, kind and answer:")
    for k, n in sorted(kinds.items(), key=lambda kv: -kv[1]):
        print(f"  {n:5d}  {k}")
    print("the true entry's answers:", {v: sum(1 for _, t in trials if t["true_entry"] == v) for v in sorted(set(t["true_entry"] for _, t in trials))})

    sheet_err = [t["sheet_camera_error_mm"] for _, t in trials]
    marker_err = [t["marker_camera_error_mm"] for _, t in absolute]
    print(f"\nthe camera's centre at install, absolute scenes: the sheet p50 {fmt(quantile(sheet_err, .5))}, p99 {fmt(quantile(sheet_err, .99))}, "
          f"max {fmt(quantile(sheet_err, 1))} mm; the markers on the same scenes p50 {fmt(quantile(marker_err, .5))}, "
          f"p99 {fmt(quantile(marker_err, .99))}, max {fmt(quantile(marker_err, 1))} mm")
    sess = [s.get("session") or {} for s in scenes]
    sh = [x.get("sheet", {}).get("claw_error_mm", {}).get("p99") for x in sess]
    mk = [x.get("sheet", {}).get("marker_claw_error_mm", {}).get("p99") for x in sess]
    both = [(a, b) for a, b in zip(sh, mk) if a is not None and b is not None]
    print(f"per-scene claw error p99 where the sheet placed claws ({len(both)} scenes), median over scenes: "
          f"through the sheet's extrinsics {fmt(quantile([a for a, _ in both], .5))} mm, the markers' {fmt(quantile([b for _, b in both], .5))} mm; "
          f"worst {fmt(quantile([a for a, _ in both], 1))} / {fmt(quantile([b for _, b in both], 1))} mm")
    verified = sum(x.get("sheet", {}).get("cycles_verified", 0) for x in sess)
    unverified = sum(x.get("sheet", {}).get("cycles_unverified", 0) for x in sess)
    disagree = sum(x.get("sheet", {}).get("cycles_disagree", 0) for x in sess)
    placed = sum(x.get("sheet", {}).get("claws_placed", 0) for x in sess)
    agree = sum(x.get("sheet", {}).get("claws_agree", 0) for x in sess)
    sheet_right = sum(x.get("sheet", {}).get("disagree_sheet_right", 0) for x in sess)
    sheet_wrong = sum(x.get("sheet", {}).get("sheet_wrong", 0) for x in sess)
    print(f"cycles: {verified} verified, {unverified} unverified, {disagree} disagree; claws the sheet placed: {placed}, "
          f"{agree} agree; where they disagreed the sheet was right on {sheet_right}; the sheet's tube wrong on {sheet_wrong}")
    by_res = {}
    for s, x in zip(scenes, sess):
        res = s["drawn"].split(",")[0]
        ms = x.get("sheet", {}).get("frame_ms", {}).get("p50")
        if ms is not None:
            by_res.setdefault(res, []).append(ms)
    for res, v in sorted(by_res.items()):
        print(f"sheet stage time a frame at {res} (p50 of the scenes' p50s, while the pipeline ran): {fmt(quantile(v, .5), 0)} ms over {len(v)} scenes")

    # Camera moves: on scenes whose head panned (a fault drawn) and on the others (a move
    # re-solved there is a false alarm, or the head's creep taken up).
    panned = [x for s, x in zip(scenes, sess) if "camera_pan" in s["drawn"]]
    still = [x for s, x in zip(scenes, sess) if "camera_pan" not in s["drawn"]]
    moved = lambda xs: sum(1 for x in xs if x.get("extrinsics", {}).get("changes", {}).get("camera_moved", 0) > 0)
    print(f"camera moves re-solved: on {moved(panned)} of {len(panned)} scenes whose head panned, on {moved(still)} of {len(still)} others")
    pan_scenes = [s for s in scenes if "camera_pan" in s["drawn"]]
    print(f"  the panned scenes' claws: {sum(s['placements'] for s in pan_scenes)} placements, {sum(s['in_true_tube'] for s in pan_scenes)} in their true tube, "
          f"{sum(s['wrong_unflagged'] for s in pan_scenes)} wrong and unflagged")

    wrong_abs = [(s, t) for s, t in trials if t["install_from_sheet"] == "wrong"]
    for s, t in wrong_abs:
        print(f"ABSOLUTE AND WRONG: scene {s['scene']}: {s['drawn']}")
    total = lambda key: sum(s[key] or 0 for s in scenes)
    errors = [e for s in scenes for e in (s.get("errors_mm") or [])]
    print(f"\nscenes {scenes[0]['scene']}-{scenes[-1]['scene']}; claws: {total('placements')} placements, {total('in_true_tube')} in their true tube, "
          f"{total('wrong_unflagged')} wrong and unflagged, {total('flagged')} flagged, {total('missing')} missing"
          + (f"; p50 {fmt(quantile(errors, .5), 3)}, p99 {fmt(quantile(errors, .99), 3)} mm" if errors else ""))


if __name__ == "__main__":
    main(sys.argv[1:])
