"""Input/output: the SQLite result store and trajectory export."""
