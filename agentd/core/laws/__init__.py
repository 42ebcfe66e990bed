"""agentd's own laws (registered as entry points in the group `agentd.laws`)."""
