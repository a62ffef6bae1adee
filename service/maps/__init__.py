"""Maps: semantic map and fusion, Eq. 2 tables, live maps, pictures; imports core, perception."""
