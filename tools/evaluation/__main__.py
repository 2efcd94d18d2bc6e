from odomlearn.tools.evaluation.cli import main

raise SystemExit(main())
