"""Code shared by every odomlearn service, the offline evaluation and the tests."""
