"""The benchmark: a versioned suite of tasks, one evaluation protocol, a results database, a leaderboard.

``ca-env bench run`` evaluates policies on suite ``v1`` (the default; random round-robin, fixed seeds and rounds)
into an SQLite file and writes the leaderboard (``out/leaderboard/`` by default; the committed
``leaderboard/`` with ``make leaderboard``); ``ca-env bench show`` prints the ranking.
Pieces: :mod:`.suite` (tasks), :mod:`.protocol` (the one evaluation function), :mod:`.scoring` (metrics and the
ranking formula), :mod:`.store` (SQLite), :mod:`.runner` (parallel, resumable runs),
:mod:`.identity` (one entry per policy), :mod:`.report` (Markdown, HTML, plots, GIFs).
"""
