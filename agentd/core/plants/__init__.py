"""agentd's own plants (registered as entry points in the group `agentd.plants`)."""
