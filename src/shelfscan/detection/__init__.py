"""Box detection on the front-side map: what the map is for (thesis §1, §2.1)."""
