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
) -> Path:
    """One HTML page beside ``figure_dir``, which it embeds (figures stay self-contained).

    Args:
        path: report file.
        benchmark: the benchmark flow's result (rows, summary, config).
        figure_dir: folder of the per (dataset, model) prediction figures.
        champions: ``(registered model, version, RMSE)``.
        checks: lines on champions reloaded in a fresh process.
    """
    table = comparison_html(benchmark["summary"])
    body = table[table.index("<h2>") : table.index("</body>")]
    rows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{v}</td><td>{r:.4g}</td></tr>" for n, v, r in champions
    )
    figures = "".join(
        f'<h3>{html.escape(f.stem)}</h3><iframe src="{figure_dir.name}/{f.name}" '
        'width="100%" height="340" style="border:0"></iframe>'
        for f in sorted(figure_dir.glob("*.html"))
    )
    checked = "".join(f"<li>{html.escape(line)}</li>" for line in checks)
    config = html.escape(str(benchmark["config"]))
    page = (
        "<html><head><meta charset='utf-8'><title>Deft report</title></head><body>"
        f"<h1>Deft: dynamics models</h1><p>Configuration: {config}</p>{body}"
        "<h2>Champions in the MLflow registry</h2><table><tr><th>model</th><th>version</th>"
        f"<th>test RMSE</th></tr>{rows}</table>"
        f"<h2>Champions reloaded in a fresh process</h2><ul>{checked}</ul>"
        f"<h2>Free simulations on the test data (mean +/- 2 std)</h2>{figures}</body></html>"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(page)
    tmp.replace(path)
    return path
