"""Replace the rows of some claims (every experiment they name) in the committed claims by a new claims run's."""
import sys
import pandas as pd
from dpnlab.commands.claims import markdown, readme_table
old_dir, new_dir, note = sys.argv[1], sys.argv[2], sys.argv[3]
claims = set(sys.argv[4:])
old = pd.read_csv(f"{old_dir}/claims.csv", keep_default_na=False)
new = pd.read_csv(f"{new_dir}/claims.csv", keep_default_na=False)
new = new[new["claim"].isin(claims)]
rows, done = [], set()
for r in old.to_dict("records"):
    if r["claim"] in claims:
        if r["claim"] not in done:
            done.add(r["claim"])
            rows += new[new["claim"] == r["claim"]].to_dict("records")
    else:
        rows.append(r)
assert done == claims, claims - done
table = pd.DataFrame(rows, columns=old.columns)
text = markdown(table, {"report.experiment": "(all)", "rows": note})
warn = [ln for ln in open(f"{old_dir}/claims.md").read().splitlines() if ln.startswith("- warning: ")]
if warn:
    text = text.replace("\n## Rules", "".join(w + "\n" for w in warn) + "\n## Rules", 1)
open(f"{old_dir}/claims.md", "w").write(text)
table.to_csv(f"{old_dir}/claims.csv", index=False)
open(f"{old_dir}/claims_readme.md", "w").write(readme_table(table))
print(table[["claim", "experiment", "verdict"]].to_string())
