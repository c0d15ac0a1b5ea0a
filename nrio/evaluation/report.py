"""Console tables of metrics (rich)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

COLUMNS = (
    ("ape_xy_rmse", "xy RMSE [m]", "{:.4f}"),
    ("ape_xyz_rmse", "xyz RMSE [m]", "{:.4f}"),
    ("ape_rot_deg_rmse", "rot RMSE [deg]", "{:.2f}"),  # "n/a": no rotation estimated
    ("valid_fraction", "valid", "{:.1%}"),
    ("num_frames", "frames", "{:d}"),
    ("frames_per_s", "frames/s", "{:,.0f}"),
)


LOW_VALID_MARK = " (!)"


def print_table(metrics: dict[str, float], methods: list[str], splits: list[str]) -> None:
    """One row per method and split (pooled), then one per sequence.

    A split where the method estimated fewer than half of the frames (``low_valid``) has its
    valid share marked "(!)"; a rotation column reads "n/a" where no rotation was estimated.
    """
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
                    if v is None:
                        scored = base + "ape_xy_rmse" in metrics
                        cells.append("n/a" if key == "ape_rot_deg_rmse" and scored else "-")
                        continue
                    cell = fmt.format(int(v) if fmt == "{:d}" else v)
                    if key == "valid_fraction" and metrics.get(base + "low_valid"):
                        cell += LOW_VALID_MARK
                    cells.append(cell)
                table.add_row(m, s, seq, *cells)
    Console(width=140).print(table)
    if any(k.endswith("/low_valid") for k in metrics):
        Console(width=140).print(
            f"{LOW_VALID_MARK.strip()}: the method estimated fewer than half of the split's "
            "frames; its figures are mostly of held poses"
        )
