"""The air side: the simulated swarm and its relay, sending each round over MAVLink."""
