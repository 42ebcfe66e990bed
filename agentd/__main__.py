from agentd.runtime.cli import main

raise SystemExit(main())
