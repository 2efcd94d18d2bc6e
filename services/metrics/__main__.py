from odomlearn.services.metrics.node import main

raise SystemExit(main())
