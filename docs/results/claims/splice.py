"""Replace some rows of the committed claims by a new claims run's, keep every other row.

    python splice.py OLD NEW "rows note" [--claims a,b] [--experiments x,y]

A row (claim, experiment) is replaced when its claim is in ``--claims`` or its experiment in
``--experiments``; the new run's rows so selected take their place (after the claim's kept rows;
a claim the old table lacks goes at the end). Why: the committed claims come from several
stores (machines are lent, their stores are lost), so a new store can recompute only the
experiments it holds; this keeps the others as they were and says so in claims.md's note.
"""
import argparse

import pandas as pd

from dpnlab.commands.claims import markdown, readme_table

ap = argparse.ArgumentParser()
ap.add_argument("old_dir")
ap.add_argument("new_dir")
ap.add_argument("note")
ap.add_argument("--claims", default="")
ap.add_argument("--experiments", default="")
args = ap.parse_args()
claims = {c for c in args.claims.split(",") if c}
exps = {e for e in args.experiments.split(",") if e}
assert claims or exps, "name --claims or --experiments"

old = pd.read_csv(f"{args.old_dir}/claims.csv", keep_default_na=False)
new = pd.read_csv(f"{args.new_dir}/claims.csv", keep_default_na=False)


def selected(df: pd.DataFrame) -> pd.Series:
    return df["claim"].isin(claims) | df["experiment"].isin(exps)


new = new[selected(new)]
assert len(new), "the new claims run has no row so selected"
rows = []
for claim in dict.fromkeys(old["claim"]):                 # the old order of the claims
    block = old[old["claim"] == claim]
    rows += block[~selected(block)].to_dict("records") + new[new["claim"] == claim].to_dict("records")
rows += new[~new["claim"].isin(set(old["claim"]))].to_dict("records")
table = pd.DataFrame(rows, columns=old.columns)
text = markdown(table, {"report.experiment": "(all)", "rows": args.note})
warn = [ln for ln in open(f"{args.old_dir}/claims.md").read().splitlines() if ln.startswith("- warning: ")]
if warn:
    text = text.replace("\n## Rules", "".join(w + "\n" for w in warn) + "\n## Rules", 1)
open(f"{args.old_dir}/claims.md", "w").write(text)
table.to_csv(f"{args.old_dir}/claims.csv", index=False)
open(f"{args.old_dir}/claims_readme.md", "w").write(readme_table(table))
print(table[["claim", "experiment", "verdict"]].to_string())
