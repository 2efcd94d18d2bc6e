from odomlearn.services.recorder.node import main

raise SystemExit(main())
