"""What proves the product: the fault campaign, the fuzzer, the MAVLink benchmark."""
