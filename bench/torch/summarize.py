"""Medians of side_by_side.sh's runs, and ours ÷ PyTorch per row (samples/s)."""
import collections, json, statistics, sys

runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    j = json.loads(line)
    if j["who"] == "torch":
        r = j["row"]
        case = ("particle" if r.get("case") == "particle"
                else "visual-64x64-frozen" if r.get("frozen") else "visual-64x64")
        runs[(case, r["model"], r["threads"], "torch")].append(r["samples_per_second"])
    else:
        for r in j["row"]["rows"]:
            runs[(r["case"], r["model"], j["threads"], "candle")].append(r["samples_per_second"])
print("| case | model | threads | ours (runs) | PyTorch (runs) | ours ÷ PyTorch |")
print("|---|---|---|---|---|---|")
for key in sorted({k[:3] for k in runs}):
    ours, theirs = runs.get(key + ("candle",), []), runs.get(key + ("torch",), [])
    if not ours or not theirs:
        continue
    mo, mt = statistics.median(ours), statistics.median(theirs)
    fmt = lambda v: ", ".join(f"{x:,.0f}" for x in v)
    print(f"| {key[0]} | {key[1]} | {key[2]} | **{mo:,.0f}** ({fmt(ours)}) | **{mt:,.0f}** ({fmt(theirs)}) | {mo / mt:.2f} |")
