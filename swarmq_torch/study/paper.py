"""The paper's numbers: Tables II and III, Section V.B and the p-values of Section V.C.2 (one home for
every comparison with the paper)."""

#: ``(mean, std)`` over 10 trials, team steps after episode 3000 (Table II) and the first-to-last gap
#: (Table III), per method.
PAPER = {
    "team_steps_after": {"sql": (378.0, 103.2), "sql-d": (128.0, 2.1), "sql-sie": (98.5, 0.2)},
    "gap_after": {"sql": (298.2, 103.4), "sql-d": (41.1, 2.5), "sql-sie": (21.3, 0.3)},
    "p_team_steps": {"sql-sie vs sql": 9.15e-8, "sql-sie vs sql-d": 7.17e-20},
    "p_gap": {"sql-sie vs sql": 1.08e-7, "sql-sie vs sql-d": 2.08e-15},
    "roi_best_steps": [5, 2, 5, 8],
}
