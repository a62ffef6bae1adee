"""Maps: semantic map and fusion, live maps, snapshots, pictures; imports core and perception."""
