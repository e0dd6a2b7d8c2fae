"""The benchmark: a versioned suite of tasks, one evaluation protocol, a results database, a leaderboard.

``ca-env bench run`` evaluates policies on suite ``v0`` (random round-robin, fixed seeds and rounds)
into an SQLite file and writes ``leaderboard/``; ``ca-env bench show`` prints the ranking.
Pieces: :mod:`.suite` (tasks), :mod:`.protocol` (the one evaluation function), :mod:`.scoring` (metrics and the
ranking formula), :mod:`.store` (SQLite), :mod:`.runner` (parallel, resumable runs),
:mod:`.report` (Markdown, HTML, plots, GIFs).
"""
