from finevln.cli import main

raise SystemExit(main())
