"""Core: settings, db, models, job queue, auth, errors, PNGs, REST shapes; imports no room."""
