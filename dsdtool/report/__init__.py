"""Report tables (CSV + Markdown) and plots (PNG) from scores files and metric CSVs.

``write_tables(cfg)`` and ``write_plots(cfg)`` are what ``dsdtool report tables`` /
``report plots`` (and the demo) call; ``dsdtool.report.columns`` owns the column names, ``dsdtool.report.runs`` the tables over runs.
"""

from dsdtool.report.plots import write_plots
from dsdtool.report.tables import (
    layer_table,
    method_table,
    metric_csv_table,
    runs_table,
    write_tables,
)

__all__ = ["layer_table", "method_table", "metric_csv_table", "runs_table", "write_plots", "write_tables"]
