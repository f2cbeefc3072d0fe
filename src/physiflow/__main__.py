from physiflow.cli import main

raise SystemExit(main())
