from services.search_collector.node import main

main()
