"""Road-network building, invariants, save/load, nearest-segment queries and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyproj import Geod

from roadpred._errors import NetworkError
from roadpred.network import (
    NetworkConfig,
    RoadNetwork,
    TableConfig,
    default_pbf_path,
    export_geojson,
    network_build,
    network_from_arrays,
    network_from_graphml,
    network_from_osm,
    network_from_table,
    network_load,
)
from tests.conftest import shared


def successor_pairs(net: RoadNetwork) -> set[tuple[int, int]]:
    return {
        (int(net.edge_id[a]), int(net.edge_id[b]))
        for a in range(net.n_segments)
        for b in net.successors(a)
    }


def assert_same_network(a: RoadNetwork, b: RoadNetwork) -> None:
    for f in ("edge_id", "u", "v", "length_m", "geom_offsets", "xy", "oneway", "maxspeed_kmh"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.highway.tolist() == b.highway.tolist()
    assert a.name.tolist() == b.name.tolist()
    if a.lonlat is None:
        assert b.lonlat is None
    else:
        np.testing.assert_array_equal(a.lonlat, b.lonlat)
    np.testing.assert_array_equal(a.succ, b.succ)
    np.testing.assert_array_equal(a.succ_offsets, b.succ_offsets)
    assert a.fingerprint == b.fingerprint
    assert a.crs_metric == b.crs_metric


# --------------------------------------------------------------------------- FMM toy network
def test_toy_network_successor_lists_exact(toy_network: RoadNetwork) -> None:
    import pyogrio

    df = pyogrio.read_dataframe(shared("fmm_example_data", "toy_network", "edges.shp"))
    assert toy_network.n_segments == 30 == len(df)
    # Independent oracle: b follows a iff target(a) == source(b), from the raw table.
    expected = {
        (int(a.id), int(b.id))
        for a in df.itertuples()
        for b in df.itertuples()
        if int(a.target) == int(b.source)
    }
    assert successor_pairs(toy_network) == expected
    # A few lists pinned by hand from the drawing of the toy grid.
    succ = {
        int(toy_network.edge_id[i]): sorted(
            int(toy_network.edge_id[j]) for j in toy_network.successors(i)
        )
        for i in range(toy_network.n_segments)
    }
    assert succ[2] == [1, 5]
    assert succ[5] == [6, 10, 13, 17]
    assert succ[14] == [15, 23, 25]
    assert toy_network.planar and toy_network.crs_metric == "planar"
    assert toy_network.length_m[toy_network.index_of([1])[0]] == pytest.approx(1.0)


def test_toy_network_scc_keeps_strong_component() -> None:
    net = network_from_table(
        shared("fmm_example_data", "toy_network", "edges.shp"), table=TableConfig(planar=True)
    )
    assert net.n_segments == 26
    assert net.meta["largest_scc_fraction"] == pytest.approx(26 / 30)
    # Every kept segment reaches every other one.
    g = nx.DiGraph(list(successor_pairs(net)))
    assert nx.is_strongly_connected(g)


# --------------------------------------------------------------------------- Helsinki (OSM PBF)
def test_helsinki_builds_with_valid_successors(helsinki: RoadNetwork) -> None:
    net = helsinki
    assert 1000 < net.n_segments < 2000
    assert net.crs_metric == "EPSG:32635"  # UTM 35N for lon 24.9
    for a in range(net.n_segments):
        for b in net.successors(a):
            assert net.v[a] == net.u[b]
        for p in net.predecessors(a):
            assert net.v[p] == net.u[a]
    assert net.n_successor_pairs == int(net.succ_offsets[-1])
    info = net.info()
    assert 0.5 < info["largest_scc_fraction"] <= 1.0
    lon0, lat0, lon1, lat1 = info["bbox"]
    assert 24.9 < lon0 < lon1 < 25.0 and 60.1 < lat0 < lat1 < 60.2


def test_helsinki_lengths_are_geodesic(helsinki: RoadNetwork) -> None:
    geod = Geod(ellps="WGS84")
    for i in range(helsinki.n_segments):
        pts = helsinki.segment_lonlat(i)
        ref = geod.line_length(pts[:, 0], pts[:, 1])
        assert helsinki.length_m[i] == pytest.approx(ref, rel=1e-3)


def test_helsinki_oneway_and_splitting(helsinki: RoadNetwork) -> None:
    import osmium

    oneway_ways, twoway_ways = set(), set()
    for w in osmium.FileProcessor(str(default_pbf_path()), osmium.osm.WAY):
        ow = w.tags.get("oneway")
        if ow == "yes" or (w.tags.get("junction") == "roundabout" and ow != "no"):
            oneway_ways.add(w.id)
        elif ow in (None, "no") and w.tags.get("highway") in {"residential", "tertiary"}:
            twoway_ways.add(w.id)
    way = helsinki.edge_id // 10000
    direction = helsinki.edge_id % 2
    in_net_oneway = np.isin(way, list(oneway_ways))
    assert in_net_oneway.sum() > 50
    assert (direction[in_net_oneway] == 0).all()  # one segment, along the way
    assert helsinki.oneway[in_net_oneway].all()
    # Two-way streets: each piece in both directions (when both survive the SCC filter).
    tw = np.isin(way, list(twoway_ways))
    pieces = {}
    for eid in helsinki.edge_id[tw]:
        pieces.setdefault(int(eid) // 2, set()).add(int(eid) % 2)
    assert sum(len(v) == 2 for v in pieces.values()) > 0.8 * len(pieces)
    # Ways are split at every shared node: no interior vertex is a segment end point.
    ends = {
        tuple(p) for i in range(helsinki.n_segments) for p in helsinki.segment_lonlat(i)[[0, -1]]
    }
    for i in range(helsinki.n_segments):
        for p in helsinki.segment_lonlat(i)[1:-1]:
            assert tuple(p) not in ends


def test_helsinki_round_trip(helsinki: RoadNetwork, tmp_path: Path) -> None:
    helsinki.save(tmp_path / "net")
    assert_same_network(helsinki, network_load(tmp_path / "net"))
    # The GeoParquet is readable by geopandas with its CRS.
    import geopandas as gpd

    gdf = gpd.read_parquet(tmp_path / "net" / "segments.parquet")
    assert len(gdf) == helsinki.n_segments and gdf.crs.to_string() == "OGC:CRS84"


def test_highway_classes_are_configurable() -> None:
    net = network_from_osm(
        default_pbf_path(), config=NetworkConfig(highways=["primary", "secondary"])
    )
    assert set(net.highway.tolist()) <= {"primary", "secondary"}
    assert net.n_segments > 50


def test_osm_xml_reader(tmp_path: Path) -> None:
    xml = """<?xml version='1.0' encoding='UTF-8'?>
<osm version="0.6">
  <node id="1" lat="60.0" lon="25.0"/><node id="2" lat="60.001" lon="25.0"/>
  <node id="3" lat="60.002" lon="25.0"/><node id="4" lat="60.001" lon="25.002"/>
  <way id="10"><nd ref="1"/><nd ref="2"/><nd ref="3"/><tag k="highway" v="residential"/></way>
  <way id="11"><nd ref="2"/><nd ref="4"/><tag k="highway" v="primary"/>
    <tag k="oneway" v="-1"/></way>
  <way id="12"><nd ref="3"/><nd ref="4"/><tag k="highway" v="footway"/></way>
</osm>"""
    p = tmp_path / "tiny.osm"
    p.write_text(xml)
    net = network_from_osm(p, config=NetworkConfig(keep_largest_scc=False))
    # Way 10 is split at node 2 (shared with way 11): 2 pieces x 2 directions; way 11 is
    # oneway=-1: one segment 4 -> 2; the footway is dropped.
    assert sorted(net.edge_id.tolist()) == [100000, 100001, 100002, 100003, 110001]
    i = net.index_of([110001])[0]
    assert (net.u[i], net.v[i]) == (4, 2)
    assert successor_pairs(net) >= {(110001, 100002), (110001, 100001), (100000, 100002)}


# --------------------------------------------------------------------------- tables
BEIJING_EDGES = ("beijing_sparsetaxi_mapmatching_groundtruth", "derived_lonlat", "edges.csv.gz")


def test_beijing_derived_network_loads() -> None:
    net = network_from_table(
        shared(*BEIJING_EDGES),
        table=TableConfig(id="edge_id", source="src_node_id", target="dst_node_id"),
    )
    info = net.info()
    # 70,310 directed edges in the file; drive classes (with service roads) in the largest SCC.
    assert net.meta["n_segments_input"] == 51232
    assert info["n_segments"] == 50199 and info["n_nodes"] == 23546
    assert info["crs_metric"] == "EPSG:32650"
    assert info["mean_successors"] == pytest.approx(2.49, abs=0.01)
    assert net.meta["class_filter"]["dropped"]["footway"] == 8614
    # Without the class filter every edge of the file is considered.
    full = network_from_table(
        shared(*BEIJING_EDGES),
        table=TableConfig(
            id="edge_id", source="src_node_id", target="dst_node_id", all_classes=True
        ),
        config=NetworkConfig(keep_largest_scc=False),
    )
    assert full.n_segments == 70310


def test_stockholm_networks_load() -> None:
    web = network_from_table(
        shared("fmm_example_data", "stockholm_web_demo_epsg3006", "edges.shp"),
        table=TableConfig(id="fid", source="u", target="v"),
        config=NetworkConfig(keep_largest_scc=False),
    )
    assert web.n_segments == 15021
    assert web.crs_metric == "EPSG:32634"  # reprojected from EPSG:3006 (.prj)
    lon0, lat0, lon1, lat1 = web.info()["bbox"]
    assert 17.5 < lon0 < lon1 < 18.5 and 59.0 < lat0 < lat1 < 59.6
    # The CSV copy of the same table with --crs gives the same graph.
    csv = network_from_table(
        shared("fmm_example_data", "stockholm_web_demo_epsg3006", "edges_wkt.csv.gz"),
        table=TableConfig(id="fid", source="u", target="v", crs="EPSG:3006"),
        config=NetworkConfig(keep_largest_scc=False),
    )
    assert successor_pairs(csv) == successor_pairs(web)
    np.testing.assert_allclose(csv.length_m, web.length_m, rtol=1e-7)  # shp vs WKT rounding
    osmnx = network_from_table(
        shared("fmm_example_data", "stockholm_osmnx", "edges.shp"),
        table=TableConfig(id="fid", source="u", target="v"),
    )
    assert 1000 < osmnx.n_segments <= 1308


def test_ways_table_with_oneway_column(tmp_path: Path) -> None:
    p = tmp_path / "ways.csv"
    p.write_text(
        "id,source,target,oneway,wkt\n"
        '1,10,20,no,"LINESTRING(0 0, 100 0)"\n'
        '2,20,30,yes,"LINESTRING(100 0, 200 0)"\n'
        '3,30,10,-1,"LINESTRING(200 0, 0 0)"\n'
    )
    net = network_from_table(
        p,
        table=TableConfig(ways=True, oneway="oneway", planar=True),
        config=NetworkConfig(keep_largest_scc=False),
    )
    assert sorted(net.edge_id.tolist()) == [-4, -2, 1, 2]
    i = net.index_of([-4])[0]  # way 3 is oneway=-1: only its reverse, 10 -> 30
    assert (net.u[i], net.v[i]) == (10, 30)
    np.testing.assert_array_equal(net.segment_xy(i), [[0, 0], [200, 0]])
    assert net.oneway[net.index_of([2, -4])].all() and not net.oneway[net.index_of([1])].any()


def test_table_with_node_coordinates(tmp_path: Path) -> None:
    (tmp_path / "nodes.csv").write_text("id,lon,lat\n1,25.0,60.0\n2,25.001,60.0\n")
    (tmp_path / "edges.csv").write_text("id,source,target\n7,1,2\n8,2,1\n")
    net = network_from_table(
        tmp_path / "edges.csv", table=TableConfig(nodes=tmp_path / "nodes.csv")
    )
    assert net.n_segments == 2
    assert net.length_m[0] == pytest.approx(55.8, abs=0.2)


def test_parquet_and_geoparquet_tables(toy_network: RoadNetwork, tmp_path: Path) -> None:
    import pyogrio

    gdf = pyogrio.read_dataframe(shared("fmm_example_data", "toy_network", "edges.shp"))
    gdf.to_parquet(tmp_path / "edges.geoparquet")
    cfg = NetworkConfig(keep_largest_scc=False)
    net = network_from_table(
        tmp_path / "edges.geoparquet", table=TableConfig(planar=True), config=cfg
    )
    assert successor_pairs(net) == successor_pairs(toy_network)
    import pandas as pd

    plain = pd.DataFrame(gdf.drop(columns="geometry")).assign(wkt=gdf.geometry.to_wkt())
    plain.to_parquet(tmp_path / "edges.parquet")
    net2 = network_from_table(
        tmp_path / "edges.parquet", table=TableConfig(planar=True), config=cfg
    )
    assert successor_pairs(net2) == successor_pairs(toy_network)
    gdf.to_file(tmp_path / "edges.gpkg", driver="GPKG")
    net3 = network_build(tmp_path / "edges.gpkg", table=TableConfig(planar=True), config=cfg)
    assert successor_pairs(net3) == successor_pairs(toy_network)


def test_graphml_like_osmnx(tmp_path: Path) -> None:
    g = nx.MultiDiGraph(crs="epsg:4326")
    for n, (x, y) in {1: (25.0, 60.0), 2: (25.001, 60.0), 3: (25.001, 60.001)}.items():
        g.add_node(n, x=x, y=y)
    g.add_edge(1, 2, key=0, highway="residential", oneway=False, length=55.8)
    g.add_edge(2, 1, key=0, highway="residential", oneway=False, length=55.8)
    g.add_edge(
        2,
        3,
        key=0,
        highway="['primary', 'secondary']",
        oneway=True,
        length=111.3,
        geometry="LINESTRING (25.001 60, 25.0012 60.0005, 25.001 60.001)",
    )
    g.add_edge(3, 1, key=0, highway="service", oneway=True, length=130.0)
    p = tmp_path / "g.graphml"
    nx.write_graphml(g, p)
    net = network_from_graphml(p)
    assert net.n_segments == 4
    assert successor_pairs(net) == {(0, 1), (1, 0), (0, 2), (2, 3), (3, 0)}
    assert net.highway.tolist() == ["residential", "residential", "primary", "service"]
    assert len(net.segment_lonlat(2)) == 3
    assert net.length_m[2] == pytest.approx(111.3)


def test_graphml_undirected_or_with_text_node_ids_is_one_clear_error(tmp_path: Path) -> None:
    """An undirected GraphML gave one direction per road and then "no strongly connected road
    segments"; a text node id gave an error without the file's name, a text length a
    traceback."""
    g = nx.MultiDiGraph(crs="epsg:4326")
    for n, (x, y) in {1: (25.0, 60.0), 2: (25.001, 60.0)}.items():
        g.add_node(n, x=x, y=y)
    g.add_edge(1, 2, highway="residential")
    g.add_edge(2, 1, highway="residential")
    p = tmp_path / "u.graphml"
    nx.write_graphml(nx.MultiGraph(g), p)
    with pytest.raises(NetworkError, match=r"u\.graphml: the graph is undirected"):
        network_from_graphml(p)
    nx.write_graphml(nx.relabel_nodes(g, {1: "a1", 2: "a2"}), p)
    with pytest.raises(NetworkError, match=r"u\.graphml: node id 'a1' is not an integer"):
        network_from_graphml(p)
    nx.write_graphml(g, p)
    assert network_from_graphml(p).n_segments == 2
    g.edges[1, 2, 0]["length"] = "abc"  # was a ValueError traceback
    nx.write_graphml(g, p)
    with pytest.raises(NetworkError, match=r"u\.graphml: edge \(1, 2\) has length = 'abc'"):
        network_from_graphml(p)


# --------------------------------------------------------------------------- properties
@st.composite
def random_graphs(draw: st.DrawFn) -> tuple[list[int], list[int], np.ndarray]:
    n_nodes = draw(st.integers(2, 8))
    pairs = draw(
        st.lists(
            st.tuples(st.integers(0, n_nodes - 1), st.integers(0, n_nodes - 1)),
            min_size=1,
            max_size=20,
        )
    )
    pos = np.array(
        draw(
            st.lists(
                st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
                min_size=n_nodes,
                max_size=n_nodes,
            )
        )
    )
    return [a for a, _ in pairs], [b for _, b in pairs], pos


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(g=random_graphs())
def test_random_graphs_successors_and_round_trip(
    g: tuple, tmp_path_factory: pytest.TempPathFactory
) -> None:
    us, vs, pos = g
    coords = np.concatenate([[pos[a], pos[b]] for a, b in zip(us, vs, strict=True)])
    net = network_from_arrays(
        edge_id=np.arange(len(us)) * 7 + 3,
        u=us,
        v=vs,
        geom_offsets=np.arange(len(us) + 1) * 2,
        coords=coords,
        planar=True,
        config=NetworkConfig(keep_largest_scc=False),
    )
    expected = {
        (i * 7 + 3, j * 7 + 3) for i in range(len(us)) for j in range(len(us)) if vs[i] == us[j]
    }
    assert successor_pairs(net) == expected
    d = tmp_path_factory.mktemp("rt") / "net"
    net.save(d)
    assert_same_network(net, network_load(d))


def test_nearest_equals_brute_force(helsinki: RoadNetwork) -> None:
    import shapely

    rng = np.random.default_rng(0)
    lo, hi = helsinki.xy.min(axis=0), helsinki.xy.max(axis=0)
    pts = rng.uniform(lo - 100, hi + 100, size=(300, 2))
    k, radius = 5, 150.0
    qi, edge, dist, offset, px, py = helsinki.core.nearest(
        pts[:, 0], pts[:, 1], k=k, radius_m=radius
    )
    lines = [shapely.LineString(helsinki.segment_xy(i)) for i in range(helsinki.n_segments)]
    tree_d = np.array([[ln.distance(shapely.Point(p)) for ln in lines] for p in pts])
    for q in range(len(pts)):
        got = edge[qi == q]
        d = tree_d[q]
        order = np.lexsort((np.arange(len(d)), d))
        want = [e for e in order[:k] if d[e] <= radius]
        np.testing.assert_allclose(dist[qi == q], d[got], atol=1e-6)
        np.testing.assert_allclose(np.sort(d[got]), d[want], atol=1e-6)
    # Offsets lie on the segment and the projected point is at the reported distance.
    assert (offset >= 0).all() and (offset <= helsinki.length_m[edge] + 1e-9).all()
    np.testing.assert_allclose(np.hypot(px - pts[qi, 0], py - pts[qi, 1]), dist, atol=1e-6)


def test_index_of_and_projection(helsinki: RoadNetwork) -> None:
    idx = helsinki.index_of(helsinki.edge_id[[5, 0, 17]])
    assert idx.tolist() == [5, 0, 17]
    with pytest.raises(NetworkError, match="unknown segment id 42"):
        helsinki.index_of([42])
    lon, lat = helsinki.lonlat[:10, 0], helsinki.lonlat[:10, 1]  # type: ignore[index]
    x, y = helsinki.to_metric(lon, lat)
    np.testing.assert_allclose(np.column_stack([x, y]), helsinki.xy[:10], atol=1e-6)
    lon2, _lat2 = helsinki.to_lonlat(x, y)
    np.testing.assert_allclose(lon2, lon, atol=1e-9)


def test_exported_geojson_builds_back(tmp_path: Path) -> None:
    """``network export --geojson`` names its columns edge_id / u / v: building from it names
    the options that map them, and its list column reads without a warning (audit7)."""
    import warnings

    t = tmp_path / "edges.csv"
    t.write_text(
        "id,source,target,wkt\n"
        '1,1,2,"LINESTRING(24.940 60.170, 24.945 60.170)"\n'
        '2,2,1,"LINESTRING(24.945 60.170, 24.940 60.170)"\n'
    )
    net = network_from_table(t)
    export_geojson(net, tmp_path / "net.geojson")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(NetworkError, match="name the segment id column with --id"):
            network_from_table(tmp_path / "net.geojson")
        back = network_from_table(
            tmp_path / "net.geojson", table=TableConfig(id="edge_id", source="u", target="v")
        )
    assert back.n_segments == net.n_segments
    assert sorted(back.edge_id.tolist()) == sorted(net.edge_id.tolist())


# --------------------------------------------------------------------------- bad input
def test_bad_inputs_give_clear_errors(tmp_path: Path) -> None:
    empty = tmp_path / "empty.osm.pbf"
    empty.write_bytes(b"")
    with pytest.raises(NetworkError, match="empty"):
        network_from_osm(empty)
    corrupt = tmp_path / "corrupt.osm.pbf"
    corrupt.write_bytes(b"\x00\x00\x00\x0dnot a pbf at all" * 10)
    with pytest.raises(NetworkError, match=r"corrupt\.osm\.pbf: cannot read OSM data"):
        network_from_osm(corrupt)
    nodrive = tmp_path / "foot.osm"
    nodrive.write_text(
        "<osm version='0.6'><node id='1' lat='0' lon='0'/><node id='2' lat='0' lon='0.001'/>"
        "<way id='5'><nd ref='1'/><nd ref='2'/><tag k='highway' v='footway'/></way></osm>"
    )
    with pytest.raises(NetworkError, match="no drivable road"):
        network_from_osm(nodrive)

    t = tmp_path / "edges.csv"
    t.write_text('id,source,target,wkt\n1,1,2,"LINESTRING(0 0, 1 1)"\n')
    with pytest.raises(NetworkError, match="no column 'fid' for the segment id"):
        network_from_table(t, table=TableConfig(id="fid"))
    with pytest.raises(NetworkError, match="unknown CRS 'EPSG:999999'"):
        network_from_table(t, table=TableConfig(crs="EPSG:999999"))
    t.write_text('id,source,target,wkt\nabc,1,2,"LINESTRING(0 0, 1 1)"\n')
    with pytest.raises(NetworkError, match=r"must hold integers; row 1 has 'abc'"):
        network_from_table(t, table=TableConfig(planar=True))
    # an empty id cell said `row 2 has np.float64(nan)`
    t.write_text(
        'id,source,target,wkt\n1,1,2,"LINESTRING(0 0, 1 1)"\n,2,1,"LINESTRING(1 1, 0 0)"\n'
    )
    with pytest.raises(NetworkError, match=r"row 2 has nothing \(an empty cell\) \(1 such row"):
        network_from_table(t, table=TableConfig(planar=True))
    t.write_text('id,source,target,wkt\n1,1,2,"LINESTRING(1000 0, 2000 1)"\n')
    with pytest.raises(NetworkError, match=r"outside lon/lat range.*--crs.*--planar"):
        network_from_table(t)
    t.write_text("id,source,target,wkt\n")
    with pytest.raises(NetworkError, match="no rows"):
        network_from_table(t)
    with pytest.raises(NetworkError, match="not a saved roadpred network"):
        network_load(tmp_path)
    with pytest.raises(NetworkError, match="cannot tell the format"):
        network_build(tmp_path / "edges.xyz")


def test_tampered_saved_network_is_rejected(toy_network: RoadNetwork, tmp_path: Path) -> None:
    d = toy_network.save(tmp_path / "net")
    meta = json.loads((d / "network.json").read_text())
    meta["fingerprint"] = "0" * 64
    (d / "network.json").write_text(json.dumps(meta))
    with pytest.raises(NetworkError, match="fingerprint does not match"):
        network_load(d)


def test_geojson_export(toy_network: RoadNetwork, tmp_path: Path) -> None:
    out = export_geojson(toy_network, tmp_path / "toy.geojson")
    fc = json.loads(out.read_text())
    assert len(fc["features"]) == 30
    f2 = next(f for f in fc["features"] if f["properties"]["edge_id"] == 2)
    assert f2["properties"]["successors"] == [1, 5]
    assert f2["geometry"]["coordinates"] == [[2.0, 0.0], [2.0, 1.0]]
