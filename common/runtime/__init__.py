"""What every Zenoh process shares: flags → zenoh.Config, logging, inboxes, counters, the node lifecycle."""
