"""Client library, dataset replay and load tester of the FAPC service."""
