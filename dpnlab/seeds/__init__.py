"""S seeds of one configuration trained together: the group, its stacked update, its envs,
threads and precision. A single run is a group of one, so every run passes through here."""
