"""What crosses the network: key layout and QoS, message models, the msgpack codec."""
