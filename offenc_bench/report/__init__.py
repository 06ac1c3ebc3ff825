"""``offenc-bench report``: leaderboard tables, figures and an offline HTML page from result files.

The path from files to page, one module each (:func:`~offenc_bench.report.build.build_report` runs them all):

* :mod:`~offenc_bench.report.load`: find and check ``result.json`` files, refuse mixed input;
* :mod:`~offenc_bench.report.aggregate`: runs -> entries with the paper's and the robust statistics;
* :mod:`~offenc_bench.report.tables`: entries -> ``leaderboard.md``, ``.csv``, ``.json`` with the rules;
* :mod:`~offenc_bench.report.figures`: learning curves, head heatmap, e2e vs frozen, IQM, probe scatter;
* :mod:`~offenc_bench.report.html`: one self-contained ``index.html``.
"""
