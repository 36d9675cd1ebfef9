"""Named experiments: every method × seed of one question, then tables and figures
(`spec`: what an experiment is; `registry`: finding one by name; `run`: running it)."""
