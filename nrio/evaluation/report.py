"""Console tables of metrics (rich)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

COLUMNS = (
    ("ape_xy_rmse", "xy RMSE [m]", "{:.4f}"),
    ("ape_xyz_rmse", "xyz RMSE [m]", "{:.4f}"),
    ("ape_rot_deg_rmse", "rot RMSE [deg]", "{:.2f}"),
    ("valid_fraction", "valid", "{:.1%}"),
    ("num_frames", "frames", "{:d}"),
    ("frames_per_s", "frames/s", "{:,.0f}"),
)


def print_table(metrics: dict[str, float], methods: list[str], splits: list[str]) -> None:
    """One row per method and split (pooled), then one per sequence."""
    table = Table(title="APE (no alignment)")
    table.add_column("method")
    table.add_column("split")
    table.add_column("sequence")
    for _, title, _ in COLUMNS:
        table.add_column(title, justify="right")
    for m in methods:
        for s in splits:
            prefix = f"{m}/{s}/"
            seqs = sorted(
                {
                    k[len(prefix) :].rsplit("/", 1)[0]
                    for k in metrics
                    if k.startswith(prefix) and k[len(prefix) :].count("/") == 1
                }
            )
            for seq in ["(all)", *seqs]:
                base = prefix if seq == "(all)" else f"{prefix}{seq}/"
                cells = []
                for key, _, fmt in COLUMNS:
                    v = metrics.get(base + key)
                    cells.append("-" if v is None else fmt.format(int(v) if fmt == "{:d}" else v))
                table.add_row(m, s, seq, *cells)
    Console(width=140).print(table)
