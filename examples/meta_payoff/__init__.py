"""When does meta-learning pay off? The study of ``measure_payoff.py`` and ``search_meta.py`` (two task families)."""
