"""Core: settings, db, ORM models, auth, errors, PNG codec, REST shapes; imports no other room."""
