"""The main job's report, a page a lab would send round: a summary, the scores (RMSE, NLL,
coverage, best per dataset in bold), the figures with units, the policy stage, then the
lineage (date, commit, tracking store, dataset digests, runs and model versions)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from pipelines.runtime.files import write_text

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #1f77b4; padding-bottom: .2em; }
h2 { margin-top: 1.8em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .93em; }
th, td { border: 1px solid #ccc; padding: .3em .65em; text-align: left; }
th { background: #f0f4f8; }
tr:nth-child(even) td { background: #fafafa; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.meta { color: #555; font-size: .92em; }
code { font-size: .92em; }
iframe { border: 0; width: 100%; overflow: hidden; }
"""


def write_report(
    path: Path,
    benchmark: dict[str, Any],
    figure_dir: Path,
    champions: list[tuple[str, str, float]],
    checks: list[str],
    lineage: dict[str, Any],
    policy: dict[str, Any] | None = None,
    policy_figure_dir: Path | None = None,
) -> Path:
    """One HTML page beside ``figure_dir``, which it embeds (figures stay self-contained).

    Args:
        path: report file.
        benchmark: the benchmark flow's result (rows, summary, config).
        figure_dir: folder of the per (dataset, model) prediction figures.
        champions: ``(registered model, version, RMSE)``.
        checks: lines on champions reloaded in a fresh process.
        lineage: ``date``, ``git_commit``, ``tracking_uri`` (redacted), ``store`` and
            ``datasets`` (name -> sha256 of the stored data).
        policy: the policy stage's outcome (:func:`pipelines.flows.demo.run_policy_stage`).
        policy_figure_dir: folder of that stage's figures.
    """
    e = html.escape
    rows = benchmark["rows"]
    meta = (
        f"{e(lineage['date'])} &middot; commit <code>{e(lineage['git_commit'][:12])}</code>"
        f" &middot; tracking store <code>{e(lineage['tracking_uri'])}</code>"
    )
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>Deft report</title>"
        f"<style>{STYLE}</style></head><body><h1>Deft report</h1><p class='meta'>{meta}</p>"
        f"<h2>Summary</h2><ul>{_summary(rows, checks, policy)}</ul>"
        f"<h2>Dynamics models on the test data</h2>{_scores_table(rows)}"
        "<p class='meta'>Free simulation of the test split from its first measured outputs, "
        "original units; RMSE pooled over outputs, NLL the Gaussian negative log predictive "
        "density per sample, coverage the share of test samples inside the 95 % interval. "
        "Bold: the best per dataset. One seed and the demo's small budget "
        f"({e(_options(benchmark['config']))}), not the benchmark's.</p>"
        "<h2>Free simulations (measured, mean and central 95 % interval)</h2>"
        f"{_frames(figure_dir, 340)}"
        f"{policy_section(policy, policy_figure_dir) if policy and policy_figure_dir else ''}"
        f"<h2>Lineage</h2>{_lineage(lineage, rows, champions, checks)}"
        "</body></html>"
    )
    return write_text(path, page)


def _lowest(rows: list[dict[str, Any]], key: str, dataset: str) -> float | None:
    values = [r[key] for r in rows if r["dataset"] == dataset and r[key] is not None]
    return float(min(values)) if values else None


def _summary(rows: list[dict[str, Any]], checks: list[str], policy: dict[str, Any] | None) -> str:
    e = html.escape
    items = []
    for dataset in dict.fromkeys(r["dataset"] for r in rows):
        scored = [r for r in rows if r["dataset"] == dataset and r["rmse"] is not None]
        best = min(scored, key=lambda r: r["rmse"]) if scored else None
        if best is not None:
            items.append(
                f"<b>{e(dataset)}</b>: lowest test RMSE {best['rmse']:.4g} by "
                f"{e(best['model'])} ({len(scored)} of "
                f"{sum(r['dataset'] == dataset for r in rows)} models scored)"
            )
    ok = sum(line.startswith("ok ") for line in checks)
    items.append(f"{ok} of {len(checks)} champions reproduce their logged RMSE when reloaded "
                 "from the registry in a fresh process")  # fmt: skip
    if policy:
        tuned, ddopg = policy["tuned"], policy["ddopg"]
        verdict = "balanced" if tuned["success"] else "did not balance"
        items.append(f"PILCO-PID {verdict} the cart-pole after {tuned['iterations']} "
                     "iteration(s) from a registered model")  # fmt: skip
        items.append(f"DD-OPG on {e(ddopg['env'])}: final return {ddopg['final_return']:.1f} "
                     f"after {ddopg['env_steps']} environment steps")  # fmt: skip
    return "".join(f"<li>{item}</li>" for item in items)


def _scores_table(rows: list[dict[str, Any]]) -> str:
    e = html.escape
    head = ("<tr><th>dataset</th><th>model</th><th>RMSE</th><th>NLL</th><th>coverage95</th>"
            "<th>train s</th><th>registered version</th></tr>")  # fmt: skip
    body = []
    for r in rows:
        cells = []
        for key in ("rmse", "nll"):
            value = r[key]
            text = "diverged" if value is None else f"{value:.4g}"
            if value is not None and value == _lowest(rows, key, r["dataset"]):
                text = f"<b>{text}</b>"
            cells.append(f"<td class='num'>{text}</td>")
        coverage = "" if r["coverage95"] is None else f"{r['coverage95']:.2f}"
        cells.append(f"<td class='num'>{coverage}</td>")
        cells.append(f"<td class='num'>{r['train_seconds']:.1f}</td>")
        version = f"{e(r['registered_model'])} v{e(str(r['registered_version']))}"
        body.append(f"<tr><td>{e(r['dataset'])}</td><td>{e(r['model'])}</td>{''.join(cells)}"
                    f"<td>{version}</td></tr>")  # fmt: skip
    return f"<table>{head}{''.join(body)}</table>"


def _options(config: dict[str, Any]) -> str:
    options = config.get("options") or {}
    return (
        "; ".join(
            f"{model}: " + ", ".join(f"{k}={v}" for k, v in values.items())
            for model, values in options.items()
        )
        or "defaults"
    )


def _lineage(
    lineage: dict[str, Any], rows: list[dict[str, Any]], champions: list[tuple[str, str, float]],
    checks: list[str],
) -> str:  # fmt: skip
    e = html.escape
    datasets = "".join(
        f"<tr><td>{e(name)}</td><td><code>{e(sha)}</code></td></tr>"
        for name, sha in lineage["datasets"].items()
    )
    runs = "".join(
        f"<tr><td>{e(r['dataset'])}</td><td>{e(r['model'])}</td><td>{r['seed']}</td>"
        f"<td><code>{e(r['run_id'])}</code></td><td>{e(r['registered_model'])} "
        f"v{e(str(r['registered_version']))}</td></tr>"
        for r in rows
    )
    champion_rows = "".join(
        f"<tr><td>{e(n)}</td><td>v{e(v)}</td><td class='num'>{r:.4g}</td></tr>"
        for n, v, r in champions
    )
    checked = "".join(f"<li><code>{e(line)}</code></li>" for line in checks)
    return (
        f"<p>Parquet store <code>{e(str(lineage['store']))}</code>; the datasets as stored "
        "(sha256 of their Parquet content):</p>"
        f"<table><tr><th>dataset</th><th>sha256</th></tr>{datasets}</table>"
        "<p>MLflow runs (experiment <code>deft-sysid</code>) and the model versions they "
        "registered:</p><table><tr><th>dataset</th><th>model</th><th>seed</th><th>run id</th>"
        f"<th>registered</th></tr>{runs}</table>"
        "<p>Champions in the registry (lowest test RMSE of every version so far):</p>"
        f"<table><tr><th>model</th><th>version</th><th>test RMSE</th></tr>{champion_rows}</table>"
        f"<p>Champions reloaded in a fresh process:</p><ul>{checked}</ul>"
    )


def _frames(folder: Path, height: int) -> str:
    """Each figure of ``folder`` in a frame tall enough for it (no scrollbar of its own)."""
    return "".join(
        f'<h3>{html.escape(f.stem)}</h3><iframe src="{folder.name}/{f.name}" '
        f'height="{height + 30}" scrolling="no"></iframe>'
        for f in sorted(folder.glob("*.html"))
    )


def policy_section(policy: dict[str, Any], figure_dir: Path) -> str:
    """PILCO-PID from the registered model, the final controller's trials, DD-OPG."""
    identified, tuned, trials, ddopg = (
        policy[k] for k in ("identified", "tuned", "trials", "ddopg")
    )
    e = html.escape
    iterations = "".join(
        f"<tr><td>{c['iteration']}</td><td>{c['predicted_cost']:.4f}</td>"
        f"<td>{c['experienced_cost']:.4f}</td><td>{'yes' if c['success'] else 'no'}</td></tr>"
        for c in tuned["curve"]
    )
    gains = ", ".join(f"{e(k)} = {v:.4g}" for k, v in tuned["final_gains"].items())
    seconds = identified["interaction_seconds"] + tuned["interaction_seconds"]
    verdict = "balanced" if tuned["success"] else "did not balance"
    tracking = (
        f"cart RMS error {trials['tracking_rms'][0] * 1000:.1f} mm over the second half"
        if trials["tracking_survived"]
        else "the pole fell"
    )
    return (
        "<h1>Deft: policies</h1>"
        f"<h2>PILCO-PID from a registered model</h2><p>{e(identified['model_uri'])}: GP-NARX "
        f"fitted on {identified['rollouts']} white-noise rollouts (dataset "
        f"{e(identified['dataset'])}). PILCO-PID {verdict} "
        f"after {tuned['iterations']} iteration(s), {seconds:.1f} s on the plant in all; "
        f"registered {e(tuned['controller'])} with {gains}.</p>"
        "<table><tr><th>iteration</th><th>predicted cost</th><th>experienced cost</th>"
        f"<th>balanced</th></tr>{iterations}</table>"
        f"<p>The final controller balances through pushes up to {trials['largest_push']} rad/s; "
        f"tracking a sine on the cart: {tracking}.</p>"
        f"<h2>DD-OPG</h2><p>{e(ddopg['env'])}: first return {ddopg['first_return']:.1f}, final "
        f"return (mean of the last 5) {ddopg['final_return']:.1f} after {ddopg['env_steps']} "
        f"environment steps; registered {e(ddopg['registered'])}.</p>"
        f"{_frames(figure_dir, 520)}"
    )
