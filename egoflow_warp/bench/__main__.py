from egoflow_warp.bench import main

raise SystemExit(main())
