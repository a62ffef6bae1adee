"""Labels: Eq. 4, pseudo labels, tasks after a flight; imports core, maps, perception."""
