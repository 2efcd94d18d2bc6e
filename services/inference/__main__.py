from odomlearn.services.inference.node import main

raise SystemExit(main())
