from calibration.wizard import main

raise SystemExit(main())
