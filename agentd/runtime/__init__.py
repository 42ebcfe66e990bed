"""The imperative shell: agent and observer processes over Zenoh, the launcher, presence,
Zenoh configuration, signal handling and the command line. Holds no mathematics."""
