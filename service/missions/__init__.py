"""Missions: missions and frames, the planners (Eq. 1-2) and flight model; imports core, maps."""
