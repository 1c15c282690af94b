from atlasvla.cli import main

raise SystemExit(main())
