from odomlearn.services.trainer.node import main

raise SystemExit(main())
