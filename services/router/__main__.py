from odomlearn.services.router.node import main

raise SystemExit(main())
