"""The processes `coperc run` starts: world, one vehicle per CAV, ego (`coperc agent ROLE --help`)."""
