"""Generated gRPC stubs of makegnn.v1 (scripts/gen_stubs.py). Do not edit."""
