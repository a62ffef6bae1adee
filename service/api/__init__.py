"""API: thin REST endpoints, one module per resource, and their dependencies; imports every room."""
