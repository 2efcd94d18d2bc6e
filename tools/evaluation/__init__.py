"""`odomlearn eval`: the paper's offline evaluation (Table 1, Figs. 4–6, a learning curve).

datasets.py  training stream and test sequences (simulated and cached as fused MCAP, or any recording)
methods.py   the compared methods: wheel odometry, EKF, online/batch learning, FFNN, honesty rows
report.py    metrics per sequence, aggregation (mean ± std), tables, TUM export, report.md
plots.py     the figures (matplotlib, Agg)
cli.py       the command: argument parsing and orchestration, with progress bars

See docs/evaluation.md.
"""
