"""The main job's report: the comparison table, the registry's champions and the figures."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from pipelines.bench_sysid import comparison_html


def write_report(
    path: Path,
    benchmark: dict[str, Any],
    figure_dir: Path,
    champions: list[tuple[str, str, float]],
    checks: list[str],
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
        policy: the policy stage's outcome (:func:`pipelines.demo.run_policy_stage`).
        policy_figure_dir: folder of that stage's figures.
    """
    table = comparison_html(benchmark["summary"])
    body = table[table.index("<h2>") : table.index("</body>")]
    rows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{v}</td><td>{r:.4g}</td></tr>" for n, v, r in champions
    )
    figures = _frames(figure_dir, 340)
    checked = "".join(f"<li>{html.escape(line)}</li>" for line in checks)
    config = html.escape(str(benchmark["config"]))
    page = (
        "<html><head><meta charset='utf-8'><title>Deft report</title></head><body>"
        f"<h1>Deft: dynamics models</h1><p>Configuration: {config}</p>{body}"
        "<h2>Champions in the MLflow registry</h2><table><tr><th>model</th><th>version</th>"
        f"<th>test RMSE</th></tr>{rows}</table>"
        f"<h2>Champions reloaded in a fresh process</h2><ul>{checked}</ul>"
        f"<h2>Free simulations on the test data (mean +/- 2 std)</h2>{figures}"
        f"{policy_section(policy, policy_figure_dir) if policy and policy_figure_dir else ''}"
        "</body></html>"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(page)
    tmp.replace(path)
    return path


def _frames(folder: Path, height: int) -> str:
    return "".join(
        f'<h3>{html.escape(f.stem)}</h3><iframe src="{folder.name}/{f.name}" '
        f'width="100%" height="{height}" style="border:0"></iframe>'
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
