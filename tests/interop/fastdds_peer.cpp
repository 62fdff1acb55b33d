// An independent ROS 2 peer on eProsima Fast DDS 2.9 (Debian 12's libfastrtps-dev, the DDS
// that ROS 2 uses by default) for edam's interop test (tests/integration/interop.rs).
//
// It plays a camera from a raw frame list that the test writes (see `read_manifest`):
// `/endoscope/camera_info` (reliable, transient local), `/endoscope/image_raw` (rgb8) and
// `/endoscope/depth` (32FC1 metres, NaN invalid), best effort, with the dataset's stamps, and
// optionally `/clock`. It listens to `/edam/pose`, `/tf` and `/edam/map_chunk` and prints one
// JSON line with what it sent and what came back.
//
// No ROS 2 installation is involved: the types are written here by hand (Fast CDR, as
// `fastddsgen -typeros2` would generate them) under the names ROS 2 gives them on DDS
// (`sensor_msgs::msg::dds_::Image_` on `rt/endoscope/image_raw`), so this talks to edam as a
// ROS 2 node on rmw_fastrtps would. Transport: UDPv4 on 127.0.0.1 only; Fast DDS's built-in
// shared-memory transport and data sharing are off, so everything goes over the wire (edam's
// RustDDS has no shared memory anyway).
//
// Exit status: 0 when poses arrived, 1 when edam's endpoints did not match or nothing came
// back, 2 on bad input.
//
// Build: g++ -std=c++17 -O2 fastdds_peer.cpp -o fastdds_peer -lfastrtps -lfastcdr

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/publisher/DataWriter.hpp>
#include <fastdds/dds/publisher/Publisher.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iomanip>
#include <limits>
#include <map>
#include <memory>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastcdr::Cdr;
using eprosima::fastcdr::FastBuffer;
using eprosima::fastrtps::rtps::SerializedPayload_t;

// ------------------------------------------------------------------ the ROS 2 types

struct Time {
  int32_t sec = 0;
  uint32_t nanosec = 0;
  void ser(Cdr& c) const { c << sec << nanosec; }
  void de(Cdr& c) { c >> sec >> nanosec; }
  int64_t ns() const { return int64_t(sec) * 1000000000LL + nanosec; }
  static Time of_ns(int64_t ns) {
    Time t;
    t.sec = int32_t(ns / 1000000000LL);
    t.nanosec = uint32_t(ns % 1000000000LL);
    return t;
  }
};

struct Header {
  Time stamp;
  std::string frame_id;
  void ser(Cdr& c) const {
    stamp.ser(c);
    c << frame_id;
  }
  void de(Cdr& c) {
    stamp.de(c);
    c >> frame_id;
  }
  size_t bound() const { return 8 + 8 + frame_id.size() + 1; }
};

struct Image {
  static constexpr const char* NAME = "sensor_msgs::msg::dds_::Image_";
  Header header;
  uint32_t height = 0, width = 0;
  std::string encoding;
  uint8_t is_bigendian = 0;
  uint32_t step = 0;
  std::vector<uint8_t> data;
  void ser(Cdr& c) const {
    header.ser(c);
    c << height << width << encoding << is_bigendian << step << data;
  }
  void de(Cdr& c) {
    header.de(c);
    c >> height >> width >> encoding >> is_bigendian >> step >> data;
  }
  // Every field plus its worst alignment padding (8), and the encapsulation header.
  size_t bound() const { return 4 + header.bound() + 8 * 8 + encoding.size() + 1 + data.size(); }
};

struct RegionOfInterest {
  uint32_t x_offset = 0, y_offset = 0, height = 0, width = 0;
  bool do_rectify = false;
  void ser(Cdr& c) const { c << x_offset << y_offset << height << width << do_rectify; }
};

struct CameraInfo {
  static constexpr const char* NAME = "sensor_msgs::msg::dds_::CameraInfo_";
  Header header;
  uint32_t height = 0, width = 0;
  std::string distortion_model;
  std::vector<double> d;
  std::array<double, 9> k{}, r{};
  std::array<double, 12> p{};
  uint32_t binning_x = 0, binning_y = 0;
  RegionOfInterest roi;
  void ser(Cdr& c) const {
    header.ser(c);
    c << height << width << distortion_model << d << k << r << p << binning_x << binning_y;
    roi.ser(c);
  }
  void de(Cdr&) {}
  size_t bound() const {
    return 4 + header.bound() + 16 * 8 + distortion_model.size() + 1 + 8 * (d.size() + 30);
  }
};

struct Clock {
  static constexpr const char* NAME = "rosgraph_msgs::msg::dds_::Clock_";
  Time clock;
  void ser(Cdr& c) const { clock.ser(c); }
  void de(Cdr& c) { clock.de(c); }
  size_t bound() const { return 4 + 16; }
};

struct Vec3 {
  double x = 0, y = 0, z = 0;
  void de(Cdr& c) { c >> x >> y >> z; }
};

struct Quat {
  double x = 0, y = 0, z = 0, w = 1;
  void de(Cdr& c) { c >> x >> y >> z >> w; }
};

struct PoseStamped {
  static constexpr const char* NAME = "geometry_msgs::msg::dds_::PoseStamped_";
  Header header;
  Vec3 position;
  Quat orientation;
  void ser(Cdr&) const {}
  void de(Cdr& c) {
    header.de(c);
    position.de(c);
    orientation.de(c);
  }
  size_t bound() const { return 4096; }
};

struct TransformStamped {
  Header header;
  std::string child_frame_id;
  Vec3 translation;
  Quat rotation;
  void de(Cdr& c) {
    header.de(c);
    c >> child_frame_id;
    translation.de(c);
    rotation.de(c);
  }
};

struct TfMessage {
  static constexpr const char* NAME = "tf2_msgs::msg::dds_::TFMessage_";
  std::vector<TransformStamped> transforms;
  void ser(Cdr&) const {}
  void de(Cdr& c) {
    uint32_t n = 0;
    c >> n;
    transforms.assign(n, TransformStamped{});
    for (auto& t : transforms) t.de(c);
  }
  size_t bound() const { return 4096; }
};

struct MeshChunk {
  static constexpr const char* NAME = "edam_msgs::msg::dds_::MeshChunk_";
  Header header;
  int32_t chunk_x = 0, chunk_y = 0, chunk_z = 0;
  float chunk_size_m = 0;
  uint32_t version = 0;
  std::vector<float> vertices_m, normals;
  std::vector<uint8_t> colors;
  std::vector<uint32_t> triangles;
  void ser(Cdr&) const {}
  void de(Cdr& c) {
    header.de(c);
    c >> chunk_x >> chunk_y >> chunk_z >> chunk_size_m >> version >> vertices_m >> normals >>
        colors >> triangles;
  }
  size_t bound() const { return 4096; }
};

// A TopicDataType for one of the structs above: plain (XCDR1) CDR, little endian, no key, as
// fastddsgen generates for ROS 2 messages.
template <class T>
class RosType : public TopicDataType {
 public:
  RosType() {
    setName(T::NAME);
    // Only a first guess for the writer's and reader's payload pools: the writers ask
    // getSerializedSizeProvider per sample, and the pools reallocate for larger samples.
    m_typeSize = 4096;
    m_isGetKeyDefined = false;
    // No TypeObject / TypeInformation: ROS 2's types on rmw_fastrtps match by name.
    auto_fill_type_object(false);
    auto_fill_type_information(false);
  }
  bool serialize(void* data, SerializedPayload_t* payload) override {
    const T* msg = static_cast<const T*>(data);
    FastBuffer buf(reinterpret_cast<char*>(payload->data), payload->max_size);
    Cdr c(buf, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
    payload->encapsulation = c.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
    try {
      c.serialize_encapsulation();
      msg->ser(c);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "fastdds_peer: serialising %s: %s\n", T::NAME, e.what());
      return false;
    }
    payload->length = static_cast<uint32_t>(c.getSerializedDataLength());
    return true;
  }
  bool deserialize(SerializedPayload_t* payload, void* data) override {
    T* msg = static_cast<T*>(data);
    FastBuffer buf(reinterpret_cast<char*>(payload->data), payload->length);
    Cdr c(buf, Cdr::DEFAULT_ENDIAN, Cdr::DDS_CDR);
    try {
      c.read_encapsulation();
      payload->encapsulation = c.endianness() == Cdr::BIG_ENDIANNESS ? CDR_BE : CDR_LE;
      *msg = T{};
      msg->de(c);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "fastdds_peer: bad %s sample: %s\n", T::NAME, e.what());
      return false;
    }
    return true;
  }
  std::function<uint32_t()> getSerializedSizeProvider(void* data) override {
    const T* msg = static_cast<const T*>(data);
    return [msg]() { return static_cast<uint32_t>(msg->bound()); };
  }
  void* createData() override { return new T(); }
  void deleteData(void* data) override { delete static_cast<T*>(data); }
  bool getKey(void*, eprosima::fastrtps::rtps::InstanceHandle_t*, bool) override { return false; }
};

// ------------------------------------------------------------------ input and options

[[noreturn]] void fail(const std::string& message, int code = 2) {
  std::fprintf(stderr, "fastdds_peer: %s\n", message.c_str());
  std::exit(code);
}

struct Options {
  std::string manifest;
  double rate_hz = 10.0;
  int image_readers = 2;
  int camera_info_readers = 2;
  int domain = 0;
  double match_timeout_s = 30.0;
  double settle_s = 3.0;
  double timeout_s = 60.0;
  bool clock = false;
};

const char* USAGE =
    "usage: fastdds_peer MANIFEST [--rate-hz R] [--image-readers N] [--camera-info-readers N]\n"
    "         [--domain D] [--match-timeout-s S] [--settle-s S] [--timeout-s S] [--clock]\n"
    "  --clock   also publish /clock (rosgraph_msgs/Clock) at each frame's stamp\n";

Options parse_args(int argc, char** argv) {
  Options o;
  auto value = [&](int& i) -> std::string {
    if (i + 1 >= argc) fail(std::string(argv[i]) + " needs a value\n" + USAGE);
    return argv[++i];
  };
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    try {
      if (a == "--rate-hz") o.rate_hz = std::stod(value(i));
      else if (a == "--image-readers") o.image_readers = std::stoi(value(i));
      else if (a == "--camera-info-readers") o.camera_info_readers = std::stoi(value(i));
      else if (a == "--domain") o.domain = std::stoi(value(i));
      else if (a == "--match-timeout-s") o.match_timeout_s = std::stod(value(i));
      else if (a == "--settle-s") o.settle_s = std::stod(value(i));
      else if (a == "--timeout-s") o.timeout_s = std::stod(value(i));
      else if (a == "--clock") o.clock = true;
      else if (a == "-h" || a == "--help") {
        std::fputs(USAGE, stdout);
        std::exit(0);
      } else if (!a.empty() && a[0] == '-') fail("unknown option " + a + "\n" + USAGE);
      else if (o.manifest.empty()) o.manifest = a;
      else fail("one manifest only\n" + std::string(USAGE));
    } catch (const std::logic_error&) {
      fail("bad value for " + a);
    }
  }
  if (o.manifest.empty()) fail(std::string("no manifest\n") + USAGE);
  if (!(o.rate_hz > 0)) fail("--rate-hz must be > 0");
  if (const char* d = std::getenv("ROS_DOMAIN_ID"); d && *d && o.domain == 0) o.domain = std::atoi(d);
  return o;
}

struct Frame {
  int64_t stamp_ns = 0;
  std::vector<uint8_t> rgb;    // width * height * 3
  std::vector<uint8_t> depth;  // width * height * 4: little-endian f32 metres, NaN invalid
};

struct Input {
  uint32_t width = 0, height = 0;
  std::array<double, 9> k{};
  std::vector<Frame> frames;
};

std::vector<uint8_t> read_file(const std::string& path, size_t want) {
  std::ifstream f(path, std::ios::binary);
  if (!f) fail("cannot open " + path);
  std::vector<uint8_t> bytes(want);
  f.read(reinterpret_cast<char*>(bytes.data()), std::streamsize(want));
  if (size_t(f.gcount()) != want || f.peek() != EOF)
    fail(path + ": expected exactly " + std::to_string(want) + " bytes");
  return bytes;
}

// The manifest (written by the test from a TUM-layout sequence):
//   line 1: width height
//   line 2: the 9 numbers of K, row major
//   then one line per frame: stamp_ns rgb_file depth_file (paths relative to the manifest;
//   depth_file may be `-` for none)
// Everything is read before publishing, so that the schedule is not held up by file I/O.
Input read_manifest(const std::string& path) {
  std::ifstream f(path);
  if (!f) fail("cannot open " + path);
  std::string dir = path.substr(0, path.find_last_of('/') + 1);
  Input in;
  if (!(f >> in.width >> in.height) || in.width == 0 || in.height == 0)
    fail(path + ": line 1 must be 'width height'");
  for (auto& v : in.k)
    if (!(f >> v)) fail(path + ": line 2 must hold the 9 numbers of K");
  int64_t stamp;
  std::string rgb, depth;
  size_t pixels = size_t(in.width) * in.height;
  while (f >> stamp >> rgb >> depth) {
    Frame fr;
    fr.stamp_ns = stamp;
    fr.rgb = read_file(dir + rgb, pixels * 3);
    if (depth != "-") fr.depth = read_file(dir + depth, pixels * 4);
    in.frames.push_back(std::move(fr));
  }
  if (!f.eof()) fail(path + ": frame lines must be 'stamp_ns rgb_file depth_file'");
  if (in.frames.empty()) fail(path + ": no frames");
  return in;
}

// ------------------------------------------------------------------ JSON output

std::string json_str(const std::string& s) {
  std::ostringstream o;
  o << '"';
  for (char ch : s) {
    if (ch == '"' || ch == '\\') o << '\\' << ch;
    else if (static_cast<unsigned char>(ch) < 0x20)
      o << "\\u" << std::hex << std::setw(4) << std::setfill('0') << int(ch) << std::dec;
    else o << ch;
  }
  o << '"';
  return o.str();
}

std::string json_num(double v) {
  if (!std::isfinite(v)) return "null";
  std::ostringstream o;
  o << std::setprecision(17) << v;
  return o.str();
}

template <class C>
std::string json_strs(const C& items) {
  std::string s = "[";
  for (const auto& i : items) s += (s.size() > 1 ? "," : "") + json_str(i);
  return s + "]";
}

// ------------------------------------------------------------------ the run

using Steady = std::chrono::steady_clock;

double seconds_since(Steady::time_point t0) {
  return std::chrono::duration<double>(Steady::now() - t0).count();
}

template <class T>
DataWriter* make_writer(DomainParticipant* dp, Publisher* pub, const std::string& topic,
                        const DataWriterQos& qos) {
  TypeSupport type(new RosType<T>());
  type.register_type(dp);
  Topic* t = dp->create_topic(topic, T::NAME, TOPIC_QOS_DEFAULT);
  if (!t) fail("cannot create topic " + topic, 1);
  DataWriter* w = pub->create_datawriter(t, qos);
  if (!w) fail("cannot create a writer on " + topic, 1);
  return w;
}

template <class T>
DataReader* make_reader(DomainParticipant* dp, Subscriber* sub, const std::string& topic,
                        const DataReaderQos& qos) {
  TypeSupport type(new RosType<T>());
  type.register_type(dp);
  Topic* t = dp->create_topic(topic, T::NAME, TOPIC_QOS_DEFAULT);
  if (!t) fail("cannot create topic " + topic, 1);
  DataReader* r = sub->create_datareader(t, qos);
  if (!r) fail("cannot create a reader on " + topic, 1);
  return r;
}

int publication_matches(DataWriter* w) {
  PublicationMatchedStatus s;
  w->get_publication_matched_status(s);
  return s.current_count;
}

int subscription_matches(DataReader* r) {
  SubscriptionMatchedStatus s;
  r->get_subscription_matched_status(s);
  return s.current_count;
}

std::string representation_names(const DataRepresentationQosPolicy& p) {
  std::vector<std::string> names;
  for (auto v : p.m_value)
    names.push_back(v == XCDR_DATA_REPRESENTATION    ? "XCDR1"
                    : v == XCDR2_DATA_REPRESENTATION ? "XCDR2"
                                                     : "XML");
  return json_strs(names);
}

struct ReceivedPose {
  double t_s;  // since the start of publishing
  PoseStamped msg;
};

int main(int argc, char** argv) {
  Options opt = parse_args(argc, argv);
  Input in = read_manifest(opt.manifest);

  // UDPv4 on loopback only: no shared memory (the built-in transports), nothing off the host.
  DomainParticipantQos pqos;
  pqos.name("edam_fastdds_peer");
  pqos.transport().use_builtin_transports = false;
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.push_back("127.0.0.1");
  // Bursts of fragmented images: room for a few frames in the kernel's buffers.
  udp->sendBufferSize = 4 << 20;
  udp->receiveBufferSize = 4 << 20;
  pqos.transport().user_transports.push_back(udp);
  DomainParticipant* dp =
      DomainParticipantFactory::get_instance()->create_participant(opt.domain, pqos);
  if (!dp) fail("cannot create a participant on domain " + std::to_string(opt.domain), 1);
  Publisher* pub = dp->create_publisher(PUBLISHER_QOS_DEFAULT);
  Subscriber* sub = dp->create_subscriber(SUBSCRIBER_QOS_DEFAULT);

  // edam's QoS (src/ros/topics.rs, QosKind::profile).
  auto writer_qos = [&](bool reliable, bool latched, int depth) {
    DataWriterQos q = DATAWRITER_QOS_DEFAULT;
    q.reliability().kind = reliable ? RELIABLE_RELIABILITY_QOS : BEST_EFFORT_RELIABILITY_QOS;
    q.durability().kind = latched ? TRANSIENT_LOCAL_DURABILITY_QOS : VOLATILE_DURABILITY_QOS;
    q.history().kind = KEEP_LAST_HISTORY_QOS;
    q.history().depth = depth;
    // No data representation is set: Fast DDS 2.9 announces none in its discovery data
    // (no PID_DATA_REPRESENTATION, which means XCDR1) even when the policy is set to XCDR2,
    // and Fast CDR 1.0 writes XCDR1 only (tests/interop/README.md).
    q.data_sharing().off();
    return q;
  };
  // Readers may keep more than edam's writers do without changing matching; polling is coarse,
  // so keep enough not to lose samples between takes.
  auto reader_qos = [&](bool reliable, bool latched, int depth) {
    DataReaderQos q = DATAREADER_QOS_DEFAULT;
    q.reliability().kind = reliable ? RELIABLE_RELIABILITY_QOS : BEST_EFFORT_RELIABILITY_QOS;
    q.durability().kind = latched ? TRANSIENT_LOCAL_DURABILITY_QOS : VOLATILE_DURABILITY_QOS;
    q.history().kind = KEEP_LAST_HISTORY_QOS;
    q.history().depth = depth;
    q.data_sharing().off();
    return q;
  };
  DataWriterQos qos_sensor = writer_qos(false, false, 5);
  DataWriter* w_info =
      make_writer<CameraInfo>(dp, pub, "rt/endoscope/camera_info", writer_qos(true, true, 1));
  DataWriter* w_image = make_writer<Image>(dp, pub, "rt/endoscope/image_raw", qos_sensor);
  DataWriter* w_depth = make_writer<Image>(dp, pub, "rt/endoscope/depth", qos_sensor);
  DataWriter* w_clock = nullptr;
  if (opt.clock) w_clock = make_writer<Clock>(dp, pub, "rt/clock", writer_qos(false, false, 1));
  DataReader* r_pose = make_reader<PoseStamped>(dp, sub, "rt/edam/pose", reader_qos(false, false, 200));
  DataReader* r_tf = make_reader<TfMessage>(dp, sub, "rt/tf", reader_qos(true, false, 200));
  DataReader* r_chunk =
      make_reader<MeshChunk>(dp, sub, "rt/edam/map_chunk", reader_qos(true, true, 256));

  std::ostringstream report;
  report << "{\"peer\":\"fastdds\",\"fastdds_version\":\"2.9\",\"frames_in_input\":"
         << in.frames.size() << ",\"writer_representation\":"
         << representation_names(w_image->get_qos().representation());

  // Wait until edam's nodes are there: the depth node and the tracker read camera_info and
  // the images, the depth node the depth; the tracker writes poses and /tf, the fusion node
  // chunks. The second camera_info reader is the one that made Fast DDS 2.9 abort while edam
  // announced multicast user-data locators (issue 15).
  auto t_match = Steady::now();
  auto matched = [&]() {
    return std::map<std::string, int>{
        {"camera_info_readers", publication_matches(w_info)},
        {"image_readers", publication_matches(w_image)},
        {"depth_readers", publication_matches(w_depth)},
        {"pose_writers", subscription_matches(r_pose)},
        {"tf_writers", subscription_matches(r_tf)},
        {"chunk_writers", subscription_matches(r_chunk)},
    };
  };
  std::map<std::string, int> want = {
      {"camera_info_readers", opt.camera_info_readers}, {"image_readers", opt.image_readers},
      {"depth_readers", 1}, {"pose_writers", 1}, {"tf_writers", 1}, {"chunk_writers", 1}};
  auto short_of = [&](const std::map<std::string, int>& m) {
    for (const auto& [k, v] : want)
      if (m.at(k) < v) return true;
    return false;
  };
  auto m = matched();
  while (short_of(m) && seconds_since(t_match) < opt.match_timeout_s) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    m = matched();
  }
  report << ",\"matched\":{";
  bool first_key = true;
  for (const auto& [k, v] : m) {
    report << (first_key ? "" : ",") << json_str(k) << ":" << v;
    first_key = false;
  }
  report << "},\"match_wait_s\":" << json_num(seconds_since(t_match));
  if (short_of(m)) {
    std::printf("%s}\n", report.str().c_str());
    std::fflush(stdout);
    std::fprintf(stderr, "fastdds_peer: edam's endpoints did not all match within %.0f s\n",
                 opt.match_timeout_s);
    DomainParticipantFactory::get_instance()->delete_participant(dp);
    return 1;
  }
  // Matching is seen from our side first; give the remote side a moment to see us too before
  // best-effort frames go out (500 ms was not enough on a fresh CI machine: edam's depth node
  // missed the first 5 images and the first camera info).
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));

  CameraInfo info;
  info.header.stamp = Time::of_ns(in.frames[0].stamp_ns);
  info.header.frame_id = "endoscope_optical";
  info.height = in.height;
  info.width = in.width;
  info.distortion_model = "plumb_bob";
  info.d.assign(5, 0.0);
  info.k = in.k;
  info.r = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  info.p = {in.k[0], 0, in.k[2], 0, 0, in.k[4], in.k[5], 0, 0, 0, 1, 0};
  int infos_sent = w_info->write(&info) ? 1 : 0;

  std::vector<ReceivedPose> poses;
  std::vector<std::pair<double, TfMessage>> tfs;
  std::vector<MeshChunk> chunks;
  auto start = Steady::now();
  auto drain = [&]() {
    int got = 0;
    SampleInfo si;
    PoseStamped p;
    while (r_pose->take_next_sample(&p, &si) == ReturnCode_t::RETCODE_OK) {
      if (si.valid_data) poses.push_back({seconds_since(start), p}), ++got;
    }
    TfMessage t;
    while (r_tf->take_next_sample(&t, &si) == ReturnCode_t::RETCODE_OK) {
      if (si.valid_data) tfs.emplace_back(seconds_since(start), t), ++got;
    }
    MeshChunk c;
    while (r_chunk->take_next_sample(&c, &si) == ReturnCode_t::RETCODE_OK) {
      if (si.valid_data) chunks.push_back(std::move(c)), ++got;
    }
    return got;
  };

  std::map<int64_t, double> sent;  // stamp -> publish time, s since start
  std::vector<int64_t> sent_order;
  int depths_sent = 0, late = 0, write_failures = 0;
  const double period = 1.0 / opt.rate_hz;
  Image image, depth;
  image.header.frame_id = depth.header.frame_id = "endoscope_optical";
  image.height = depth.height = in.height;
  image.width = depth.width = in.width;
  image.encoding = "rgb8";
  image.step = in.width * 3;
  depth.encoding = "32FC1";
  depth.step = in.width * 4;
  for (size_t i = 0; i < in.frames.size(); ++i) {
    Frame& fr = in.frames[i];
    double due = double(i) * period;
    // Poll the readers while waiting, so that arrival times (latencies) are fine-grained.
    double now;
    while (true) {
      drain();
      now = seconds_since(start);
      if (now >= due) break;
      std::this_thread::sleep_for(std::chrono::duration<double>(std::min(0.005, due - now)));
    }
    if (now - due > period) ++late;
    // With every image, as camera drivers publish it: a reader that matched late has it at
    // once (every 30th image, a missed first one held the map back by a second).
    if (i > 0) {
      info.header.stamp = Time::of_ns(fr.stamp_ns);
      infos_sent += w_info->write(&info) ? 1 : 0;
    }
    if (w_clock) {
      Clock c;
      c.clock = Time::of_ns(fr.stamp_ns);
      w_clock->write(&c);
    }
    image.header.stamp = depth.header.stamp = Time::of_ns(fr.stamp_ns);
    // Depth first, as a stereo scope's driver would have it ready with the image.
    if (!fr.depth.empty()) {
      depth.data = std::move(fr.depth);
      if (w_depth->write(&depth)) ++depths_sent;
      else ++write_failures;
    }
    image.data = std::move(fr.rgb);
    if (w_image->write(&image)) {
      sent[fr.stamp_ns] = seconds_since(start);
      sent_order.push_back(fr.stamp_ns);
    } else {
      ++write_failures;
    }
  }
  double publish_s = seconds_since(start);

  // Let the pipeline finish: stop when nothing new came for settle_s (after at least one
  // pose), or at timeout_s.
  double last_new = seconds_since(start);
  while (seconds_since(start) < publish_s + opt.timeout_s) {
    if (drain()) last_new = seconds_since(start);
    else if (seconds_since(start) - last_new > opt.settle_s && !poses.empty()) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  drain();

  // ---- poses: their stamps, values and latencies (the test compares them with the GT)
  std::map<int64_t, size_t> order;
  for (size_t i = 0; i < sent_order.size(); ++i) order[sent_order[i]] = i;
  std::vector<double> latencies_ms;
  std::vector<std::string> unmatched;
  std::set<std::string> pose_frames;
  std::map<int64_t, Vec3> pose_at;
  bool increasing = true, finite = true;
  double qnorm_err = 0;
  std::ostringstream pose_list;
  pose_list << "[";
  for (size_t i = 0; i < poses.size(); ++i) {
    const auto& p = poses[i].msg;
    int64_t ns = p.header.stamp.ns();
    auto s = sent.find(ns);
    if (s != sent.end()) latencies_ms.push_back((poses[i].t_s - s->second) * 1e3);
    else if (unmatched.size() < 10) unmatched.push_back(std::to_string(ns));
    if (i > 0 && ns <= poses[i - 1].msg.header.stamp.ns()) increasing = false;
    pose_frames.insert(p.header.frame_id);
    const auto& q = p.orientation;
    for (double v : {p.position.x, p.position.y, p.position.z, q.x, q.y, q.z, q.w})
      finite = finite && std::isfinite(v);
    qnorm_err = std::max(qnorm_err, std::fabs(std::sqrt(q.x * q.x + q.y * q.y + q.z * q.z +
                                                         q.w * q.w) - 1.0));
    pose_at[ns] = p.position;
    // [stamp_ns, index sent (-1: none), x, y, z, qx, qy, qz, qw]
    auto o = order.find(ns);
    pose_list << (i ? "," : "") << "[" << ns << "," << (o == order.end() ? -1 : long(o->second));
    for (double v : {p.position.x, p.position.y, p.position.z, q.x, q.y, q.z, q.w})
      pose_list << "," << json_num(v);
    pose_list << "]";
  }
  pose_list << "]";
  std::sort(latencies_ms.begin(), latencies_ms.end());
  auto pct = [&](double f) {
    return latencies_ms.empty() ? std::numeric_limits<double>::quiet_NaN()
                                : latencies_ms[size_t(f * double(latencies_ms.size() - 1))];
  };

  // ---- /tf: map -> endoscope_optical, at the poses' stamps and positions
  size_t tf_transforms = 0, tf_stamp_matched = 0, tf_compared = 0;
  double tf_pose_diff_max = 0;
  std::set<std::string> tf_pairs;
  for (const auto& [t, msg] : tfs) {
    for (const auto& tr : msg.transforms) {
      ++tf_transforms;
      int64_t ns = tr.header.stamp.ns();
      tf_pairs.insert(tr.header.frame_id + " -> " + tr.child_frame_id);
      if (sent.count(ns)) ++tf_stamp_matched;
      auto p = pose_at.find(ns);
      if (p != pose_at.end()) {
        ++tf_compared;
        double d = std::sqrt(std::pow(tr.translation.x - p->second.x, 2) +
                             std::pow(tr.translation.y - p->second.y, 2) +
                             std::pow(tr.translation.z - p->second.z, 2));
        tf_pose_diff_max = std::max(tf_pose_diff_max, d);
      }
    }
  }

  // ---- map chunks: layout, indices, finiteness, bounding box, stamps
  std::map<std::tuple<int, int, int>, const MeshChunk*> newest;
  size_t bad_layout = 0, bad_index = 0, nonfinite = 0, vertices = 0, triangles_received = 0;
  std::array<double, 3> lo{}, hi{};
  lo.fill(std::numeric_limits<double>::infinity());
  hi.fill(-std::numeric_limits<double>::infinity());
  std::set<std::string> chunk_frames;
  int64_t chunk_stamp_min = std::numeric_limits<int64_t>::max(), chunk_stamp_max = 0;
  for (const auto& c : chunks) {
    auto key = std::make_tuple(c.chunk_x, c.chunk_y, c.chunk_z);
    auto it = newest.find(key);
    if (it == newest.end() || it->second->version <= c.version) newest[key] = &c;
    size_t nv = c.vertices_m.size() / 3;
    if (c.vertices_m.size() % 3 || c.triangles.size() % 3 ||
        (!c.normals.empty() && c.normals.size() != c.vertices_m.size()) ||
        (!c.colors.empty() && c.colors.size() != c.vertices_m.size()))
      ++bad_layout;
    triangles_received += c.triangles.size() / 3;
    for (uint32_t idx : c.triangles)
      if (idx >= nv) {
        ++bad_index;
        break;
      }
    for (size_t v = 0; v < nv; ++v) {
      ++vertices;
      bool ok = true;
      for (int a = 0; a < 3; ++a) ok = ok && std::isfinite(c.vertices_m[3 * v + a]);
      if (!ok) {
        ++nonfinite;
        continue;
      }
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], double(c.vertices_m[3 * v + a]));
        hi[a] = std::max(hi[a], double(c.vertices_m[3 * v + a]));
      }
    }
    chunk_frames.insert(c.header.frame_id);
    chunk_stamp_min = std::min(chunk_stamp_min, c.header.stamp.ns());
    chunk_stamp_max = std::max(chunk_stamp_max, c.header.stamp.ns());
  }
  size_t triangles_total = 0;
  for (const auto& [k, c] : newest) triangles_total += c->triangles.size() / 3;

  report << ",\"images_sent\":" << sent.size() << ",\"depths_sent\":" << depths_sent
         << ",\"camera_infos_sent\":" << infos_sent << ",\"write_failures\":" << write_failures
         << ",\"publish_s\":" << json_num(publish_s) << ",\"late_frames\":" << late
         << ",\"first_sent_stamp_ns\":" << (sent_order.empty() ? 0 : sent_order.front())
         << ",\"last_sent_stamp_ns\":" << (sent_order.empty() ? 0 : sent_order.back())
         << ",\"poses_received\":" << poses.size()
         << ",\"poses_stamp_matched\":" << latencies_ms.size()
         << ",\"poses_stamp_unmatched\":" << json_strs(unmatched)
         << ",\"pose_stamps_increasing\":" << (increasing ? "true" : "false")
         << ",\"poses_finite\":" << (finite ? "true" : "false")
         << ",\"pose_quaternion_norm_error_max\":" << json_num(qnorm_err)
         << ",\"pose_frame_ids\":" << json_strs(pose_frames)
         << ",\"image_to_pose_ms_p50\":" << json_num(pct(0.5))
         << ",\"image_to_pose_ms_p95\":" << json_num(pct(0.95))
         << ",\"image_to_pose_ms_max\":" << json_num(pct(1.0)) << ",\"poses\":" << pose_list.str()
         << ",\"tf_messages_received\":" << tfs.size() << ",\"tf_transforms\":" << tf_transforms
         << ",\"tf_stamp_matched\":" << tf_stamp_matched << ",\"tf_frame_pairs\":"
         << json_strs(tf_pairs) << ",\"tf_compared_with_pose\":" << tf_compared
         << ",\"tf_pose_position_diff_m_max\":" << json_num(tf_pose_diff_max)
         << ",\"chunks_received\":" << chunks.size() << ",\"chunks_distinct\":" << newest.size()
         << ",\"triangles_received\":" << triangles_received
         << ",\"triangles_total\":" << triangles_total << ",\"vertices_received\":" << vertices
         << ",\"chunks_bad_layout\":" << bad_layout << ",\"chunks_bad_index\":" << bad_index
         << ",\"vertices_nonfinite\":" << nonfinite << ",\"vertices_min_m\":["
         << json_num(lo[0]) << "," << json_num(lo[1]) << "," << json_num(lo[2])
         << "],\"vertices_max_m\":[" << json_num(hi[0]) << "," << json_num(hi[1]) << ","
         << json_num(hi[2]) << "],\"chunk_frame_ids\":" << json_strs(chunk_frames)
         << ",\"chunk_stamp_ns_min\":" << (chunks.empty() ? 0 : chunk_stamp_min)
         << ",\"chunk_stamp_ns_max\":" << chunk_stamp_max << "}";
  std::printf("%s\n", report.str().c_str());
  std::fflush(stdout);

  dp->delete_contained_entities();
  DomainParticipantFactory::get_instance()->delete_participant(dp);
  if (poses.empty()) {
    std::fprintf(stderr, "fastdds_peer: no poses came back from edam\n");
    return 1;
  }
  return 0;
}
