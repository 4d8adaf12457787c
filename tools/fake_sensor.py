"""Fake SICK / Hokuyo sensor: same as `peopleflow fake-sensor ...`."""
from peopleflow.commands.fake_sensor import cli_main

raise SystemExit(cli_main())
