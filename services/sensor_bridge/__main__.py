from odomlearn.services.sensor_bridge.node import main

raise SystemExit(main())
