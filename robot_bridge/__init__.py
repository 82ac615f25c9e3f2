"""The robot bridge: zenoh transport, ROS 2 messages in CDR, console client, simulated Fetch.

- :mod:`.keys`: the key space of one robot (keys named like its ROS topics, under a prefix);
- :mod:`.messages`: the wire schema, one dataclass per ROS 2 message used (CDR via rosbags);
- :mod:`.plan`: timed joint plans with id and checksum, interpolation, limit checks;
- :mod:`.session`: zenoh session configuration (arguments / ``HRT1_ZENOH_*`` variables);
- :mod:`.robot`: the console's robot interface (connect / get_observation / send_action);
- :mod:`.client`: :class:`~robot_bridge.client.ZenohRobot`, that interface over zenoh;
- :mod:`.base_control`: the non-holonomic PD controller that drives the base on odometry;
- :mod:`.tracking`: E_trans / E_rot of an executed plan;
- :mod:`.sim`: the simulated Fetch (``hrt1 sim-robot``); :mod:`.bench`: ``hrt1 bench bridge``.

Nothing is imported here: ``import robot_bridge`` stays cheap.
"""
