"""The edge service: REST + OPC UA + the 20 Hz control loop driving the simulated cell."""
