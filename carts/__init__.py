"""Reference cart plugins: they compose drivers and Ladder loops."""
